"""Controller and emulator as two processes over UDP multicast LCM on one machine: the
way the lab's diagram is exercised without the lab (tests, ``craniodrill benchmark``).

Inside a network namespace (a private loopback with a multicast route, gone when the
processes end) wherever one can be made; the machine's real interfaces are never used.
``namespace_command()`` says how: ``unshare -n`` where this user may make one alone (root,
as in CI's container), so the processes keep their scheduling rights and the command
stream gets the real-time priority it asks for, as on the lab's machine; otherwise
``unshare -rn``, inside a user namespace too, where no real-time priority is granted.
"""

from __future__ import annotations

import dataclasses as dc
import functools
import json
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

LOOPBACK_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"


NAMESPACE_COMMANDS = (("unshare", "-n"), ("unshare", "-rn"))
NAMESPACE_UNAVAILABLE = "cannot make a network namespace here ({} failed)".format(
    " and ".join(f"`{' '.join(command)}`" for command in NAMESPACE_COMMANDS))


@functools.cache
def namespace_command() -> tuple[str, ...] | None:
    """The first of ``NAMESPACE_COMMANDS`` that makes a network namespace here (None:
    neither does)."""
    for command in NAMESPACE_COMMANDS:
        try:
            if subprocess.run([*command, "true"], capture_output=True,
                              timeout=10).returncode == 0:
                return command
        except (OSError, subprocess.TimeoutExpired):
            continue
    return None


def namespace_available() -> bool:
    return namespace_command() is not None


def in_namespace(script: str) -> list[str]:
    """The argv that runs the bash ``script`` in a new network namespace whose loopback is
    up with a multicast route (exit 97 where that fails)."""
    command = namespace_command()
    if command is None:
        raise RuntimeError(NAMESPACE_UNAVAILABLE)
    setup = "ip link set lo up && ip route add 224.0.0.0/4 dev lo || exit 97\n"
    return [*command, "bash", "-c", setup + script]


@dc.dataclass
class LoopbackRun:
    returncode: int
    controller: dict | None
    emulator: dict | None
    out_dir: Path

    def logs(self) -> str:
        """The two processes' output tails (for a failure message)."""
        return "".join(
            f"--- {name}\n" + (self.out_dir / name).read_text()[-2000:]
            for name in ("controller.log", "emulator.log") if (self.out_dir / name).exists()
        )


def run_controller_and_emulator(out_dir: Path, controller_seconds: float,
                                overrides: Sequence[str] = (),
                                timeout_s: float = 600.0) -> LoopbackRun:
    """Starts ``craniodrill sim-driver`` (for ``controller_seconds`` + 8 s at most) and
    ``craniodrill hardware`` (for ``controller_seconds``) in a new network namespace;
    returns both summaries (None where one was not written)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cli = f"{shlex.quote(sys.executable)} -m craniodrill.diagrams.cli"
    common = " ".join(f"--set {shlex.quote(item)}" for item in
                      ("simulation.progress=false", *overrides))
    common += f" --lcm-url {shlex.quote(LOOPBACK_LCM_URL)}"
    out = shlex.quote(str(out_dir))
    script = f"""
        {cli} sim-driver {common} --set simulation.max_time_s={controller_seconds + 8} \
            --out {out}/emulator > {out}/emulator.log 2>&1 &
        {cli} hardware {common} --set simulation.max_time_s={controller_seconds} \
            --out {out}/controller > {out}/controller.log 2>&1
        rc=$?
        wait
        exit $rc
    """
    result = subprocess.run(in_namespace(script), timeout=timeout_s)

    def summary(name: str) -> dict | None:
        path = out_dir / name / "summary.json"
        return json.loads(path.read_text()) if path.is_file() else None

    return LoopbackRun(result.returncode, summary("controller"), summary("emulator"), out_dir)


def run_stepped_pair(scenario, duration_s: float, lcm=None, out_dir: Path | None = None,
                     truth_log: Path | None = None, dry_run: bool = False,
                     step_s: float = 0.005, until_done: bool = False):
    """Controller and emulator stepped together in this process over ``lcm`` (a new
    ``memq://`` one by default) for ``duration_s`` of controller time, a command period
    ``step_s`` at a time: the emulator first, then the controller, whose LCM pump steps
    the emulator too while it waits. No real time, so the run is exactly repeatable;
    with ``out_dir`` (the controller's logs) and ``truth_log`` (the emulator's ground
    truth) it is a recorded run in the lab's format, which ``craniodrill replay`` reads.
    ``until_done``: stop early once the emulator has ended the trial (DRILL_STATUS
    ``done``). Returns the closed ``(EmulatorRun, HardwareRun)``."""
    from pydrake.lcm import DrakeLcm

    from craniodrill.diagrams.hardware_trial import HardwareRun
    from craniodrill.hardware.emulator import EmulatorRun

    lcm = lcm if lcm is not None else DrakeLcm("memq://")
    emulator = EmulatorRun(scenario, lcm, truth_log=truth_log)
    run = HardwareRun(scenario, lcm, dry_run=dry_run, out_dir=out_dir,
                      pump=lambda: emulator.step_to(emulator.root.get_time() + step_s))
    offset = emulator.root.get_time()
    try:
        for k in range(1, int(round(duration_s / step_s)) + 1):
            if until_done and emulator.finished:
                break
            emulator.step_to(offset + k * step_s)
            run.step_to(k * step_s)
    finally:
        run.close()
        if emulator.emulator.truth_log is not None:
            emulator.emulator.truth_log.close()
    return emulator, run
