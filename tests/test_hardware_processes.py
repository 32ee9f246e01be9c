"""Controller and emulator as two processes over UDP multicast LCM, inside a network
namespace this test makes (``unshare -n``, or ``-rn`` where that is refused) and that
goes when the processes end: the machine's real interfaces are never used."""

from __future__ import annotations

import shlex
from pathlib import Path

import lcm as lcm_python
import numpy as np
import pytest
from drake import lcmt_drake_signal, lcmt_force_torque, lcmt_iiwa_command, lcmt_iiwa_status

from craniodrill.hardware.channel_log import ALL_CHANNELS_LOG, CAMERA_LOG
from craniodrill.hardware.emulator import TRUTH_LOG
from craniodrill.hardware.log_reader import read_signal_log
from craniodrill.hardware.loopback import (
    NAMESPACE_COMMANDS,
    NAMESPACE_UNAVAILABLE,
    in_namespace,
    namespace_available,
    namespace_command,
    run_controller_and_emulator,
)

STALENESS_STOPS = ("stale_arm", "stale_force", "camera_lost")
SENDER_STAMP = {
    "ARM8_STATUS": lambda data: lcmt_iiwa_status.decode(data).utime,
    "ARM8_COMMAND": lambda data: lcmt_iiwa_command.decode(data).utime,
    "FORCE_SENSOR": lambda data: lcmt_force_torque.decode(data).timestamp,
    "DRILL_STATUS": lambda data: lcmt_drake_signal.decode(data).timestamp,
}


@pytest.mark.skipif(not namespace_available(),
                    reason=NAMESPACE_UNAVAILABLE)
def test_controller_and_emulator_processes_in_a_network_namespace(tmp_path):
    run = run_controller_and_emulator(
        tmp_path, 6.0, ["perception.mode=image", "perception.image_threads=1"], timeout_s=240)
    assert run.returncode == 0, run.logs()
    controller, emulator = run.controller, run.emulator
    if controller["stop_reason"] in STALENESS_STOPS and controller["realtime_factor"] < 0.8:
        # On a host whose CPU is taken by others (45 % steal in one CI run) a process can
        # be off the CPU for longer than the 0.1 s staleness limit. The controller must
        # then stop the arm, and it did; the rest needs a host that keeps up.
        assert controller["outcome"] == "protective_stop", controller
        pytest.skip(f"host too loaded for a real-time run: controller at "
                    f"{controller['realtime_factor']:.2f}x real time made the protective stop "
                    f"{controller['stop_reason']!r} at {controller['simulated_time_s']:.1f} s")
    assert controller["stop_reason"] == "none" and controller["outcome"] == "timeout", controller
    assert controller["simulated_time_s"] == pytest.approx(6.0, abs=0.01)
    # Paced by the wall clock: never ahead of it. How far it falls behind is the host's
    # load (0.97 on a quiet 2-core machine, 0.64 in one CI run on a loaded host).
    assert 0.0 < controller["realtime_factor"] < 1.05
    assert abs(controller["skew_force_s_median"]) < 0.02, controller
    assert controller["camera_to_command_samples"] > 10, controller
    # The controller's clock was started on the frames' phase, measured over 0.5 s of
    # 30 Hz frames.
    assert controller["frame_lock"] == "on", controller
    assert controller["frame_lock_frames"] >= 10, controller
    # The command stream asks for SCHED_FIFO: granted in a namespace of its own (root),
    # refused inside a user namespace.
    assert controller["command_stream"] == "process"
    assert controller["command_stream_realtime_priority"] is (
        namespace_command() == NAMESPACE_COMMANDS[0]), controller
    assert emulator["role"].startswith("sim-driver") and emulator["outcome"] == "timeout"
    truth = read_signal_log(tmp_path / "emulator" / TRUTH_LOG)  # what the controller never saw
    assert truth["c_true"][1].shape[1] == 320 and len(truth["tip"][0]) > 100

    times: dict[str, list[int]] = {}  # arrival, the logger's wall clock [us]
    stamps: dict[str, list[int]] = {}  # the sender's own clock in the message [us]
    for name in (ALL_CHANNELS_LOG, CAMERA_LOG):  # lcm-logger's, and the thinned frames
        log = lcm_python.EventLog(str(tmp_path / "controller" / name), "r")
        for event in iter(log.read_next_event, None):
            times.setdefault(event.channel, []).append(event.timestamp)
            if event.channel in SENDER_STAMP:
                stamps.setdefault(event.channel, []).append(SENDER_STAMP[event.channel](event.data))
        log.close()
    assert {"ARM8_STATUS", "ARM8_COMMAND", "FORCE_SENSOR", "CAMERA", "DRILL_STATUS"} <= set(times)
    # One frame in 30 of 30 Hz: one a second of the controller's wall clock (6 s on a
    # quiet host, longer on a loaded one).
    assert 0.6 * controller["wall_time_s"] - 1 <= len(times["CAMERA"]) <= (
        controller["wall_time_s"] + 2)
    # Nothing lost across the process boundary: every message the sender stamped between
    # its first and last logged one arrived. Counted on the sender's clock, because on a
    # loaded host a process's clock runs slower than the wall (DRILL_STATUS came at 7.7 Hz
    # of wall time in one CI run with the controller at 0.77x real time: late, not lost).
    # ARM8_COMMAND is stamped with the stream process's wall clock, and a period it wakes
    # up late for is skipped, not sent twice (the latest command is what counts): on a
    # busy host fewer than one a period, 0.88 in one run, without any being lost.
    for channel, rate, share in (("ARM8_STATUS", 200, 0.98), ("FORCE_SENSOR", 128, 0.98),
                                 ("ARM8_COMMAND", 200, 0.7), ("DRILL_STATUS", 10, 0.98)):
        sent = np.asarray(stamps[channel])
        assert np.all(np.diff(sent) > 0), channel  # in order, none twice
        expected = round((sent[-1] - sent[0]) * 1e-6 * rate) + 1
        assert len(sent) >= share * expected, (channel, len(sent), expected)
        assert len(sent) <= expected + 1, (channel, len(sent), expected)
    # Every command is newer than the one before, one command period apart.
    command_stamps = stamps["ARM8_COMMAND"]
    assert np.all(np.diff(command_stamps) > 0)
    assert np.median(np.diff(command_stamps)) == pytest.approx(5000, abs=100)


@pytest.mark.skipif(not namespace_available(),
                    reason=NAMESPACE_UNAVAILABLE)
def test_the_logger_stops_when_its_controller_dies_without_closing(tmp_path):
    import subprocess
    import sys
    import time

    script = f"""
import os, sys
from pydrake.lcm import DrakeLcm
from craniodrill.hardware.channel_log import ChannelLog
log = ChannelLog(DrakeLcm("udpm://239.255.76.67:7667?ttl=0"), {str(tmp_path)!r}, ("X",),
                 "CAMERA", 30)
print(log._logger.pid, flush=True)
import time; time.sleep(1.0)  # the logger is up and has its file open
os._exit(0)  # dies without close(), as a killed controller would
"""
    run = subprocess.run(in_namespace(f"{sys.executable} -c {shlex.quote(script)}"),
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    pid = int(run.stdout.split()[0])
    deadline = time.monotonic() + 10
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(f"/proc/{pid}").exists(), "lcm-logger outlived its controller"
    assert (tmp_path / ALL_CHANNELS_LOG).is_file()
