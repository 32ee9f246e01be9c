"""Controller and emulator as two processes over UDP multicast LCM, inside a network
namespace this test makes (``unshare -rn``) and that goes when the processes end: the
machine's real interfaces are never used."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys

import lcm as lcm_python
import numpy as np
import pytest
from drake import lcmt_iiwa_command

from craniodrill.hardware.channel_log import ALL_CHANNELS_LOG, CAMERA_LOG


def _namespace_available() -> bool:
    try:
        return subprocess.run(["unshare", "-rn", "true"], capture_output=True,
                              timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not _namespace_available(),
                    reason="cannot make a network namespace here (`unshare -rn` failed)")
def test_controller_and_emulator_processes_in_a_network_namespace(tmp_path):
    cli = f"{shlex.quote(sys.executable)} -m craniodrill.diagrams.cli"
    common = ("--set simulation.progress=false --set perception.mode=image "
              "--set perception.image_threads=1 --lcm-url 'udpm://239.255.76.67:7667?ttl=0'")
    script = f"""
        set -u
        ip link set lo up && ip route add 224.0.0.0/4 dev lo || exit 97
        {cli} sim-driver {common} --set simulation.max_time_s=14 --out {tmp_path}/emulator \
            > {tmp_path}/emulator.log 2>&1 &
        {cli} hardware {common} --set simulation.max_time_s=6 --out {tmp_path}/controller \
            > {tmp_path}/controller.log 2>&1
        rc=$?
        wait
        exit $rc
    """
    result = subprocess.run(["unshare", "-rn", "bash", "-c", script], timeout=240)
    logs = "".join((tmp_path / name).read_text()[-2000:]
                   for name in ("controller.log", "emulator.log") if (tmp_path / name).exists())
    assert result.returncode == 0, logs

    controller = json.loads((tmp_path / "controller" / "summary.json").read_text())
    assert controller["stop_reason"] == "none" and controller["outcome"] == "timeout", controller
    assert controller["simulated_time_s"] == pytest.approx(6.0, abs=0.01)
    assert 0.8 < controller["realtime_factor"] < 1.05  # it ran in real time
    assert abs(controller["skew_force_s_median"]) < 0.02, controller
    emulator = json.loads((tmp_path / "emulator" / "summary.json").read_text())
    assert emulator["role"].startswith("sim-driver") and emulator["outcome"] == "timeout"

    times: dict[str, list[int]] = {}
    command_stamps = []
    for name in (ALL_CHANNELS_LOG, CAMERA_LOG):  # lcm-logger's, and the thinned frames
        log = lcm_python.EventLog(str(tmp_path / "controller" / name), "r")
        for event in iter(log.read_next_event, None):
            times.setdefault(event.channel, []).append(event.timestamp)
            if event.channel == "ARM8_COMMAND":
                command_stamps.append(lcmt_iiwa_command.decode(event.data).utime)
        log.close()
    assert {"ARM8_STATUS", "ARM8_COMMAND", "FORCE_SENSOR", "CAMERA", "DRILL_STATUS"} <= set(times)
    assert 4 <= len(times["CAMERA"]) <= 7  # one frame in 30 of 30 Hz for 6 s
    # Rates across the process boundary: nothing lost.
    for channel, rate in (("ARM8_STATUS", 200), ("FORCE_SENSOR", 128), ("ARM8_COMMAND", 200),
                          ("DRILL_STATUS", 10)):
        span = (times[channel][-1] - times[channel][0]) * 1e-6
        assert len(times[channel]) / span == pytest.approx(rate, rel=0.15), channel
    # Every command is newer than the one before, one command period apart.
    assert np.all(np.diff(command_stamps) > 0)
    assert np.median(np.diff(command_stamps)) == pytest.approx(5000, abs=1)
