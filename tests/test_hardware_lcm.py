"""The hardware diagram over real LCM (memq://, in-process): start-up, every input fault
ending in a protective stop with its reason on DRILL_STATUS, the operator's stop, the dry
run, and the controller stepped together with the LCM hardware emulator."""

from __future__ import annotations

import lcm as lcm_python
import numpy as np
import pytest
from drake import (
    lcmt_drake_signal,
    lcmt_force_torque,
    lcmt_iiwa_command,
    lcmt_iiwa_status,
)
from pydrake.lcm import DrakeLcm

from craniodrill.diagrams.hardware_trial import (
    HardwareError,
    HardwareRun,
    wait_for_arm_status,
)
from craniodrill.diagrams.scenario import ScenarioError, load_scenario
from craniodrill.diagrams.trial import SIGNAL_LOG, trial_start
from craniodrill.diagrams.workcell import make_arm_plant, tip_pose
from craniodrill.diagrams.world import make_specimen_model
from craniodrill.hardware.channel_log import ALL_CHANNELS_LOG
from craniodrill.hardware.drill_status import read_status
from craniodrill.hardware.emulator import EmulatorRun
from craniodrill.hardware.lcm_camera import encode_image_array
from craniodrill.hardware.log_reader import read_signal_log
from craniodrill.hardware.loopback import run_stepped_pair
from craniodrill.hardware.timing import loop_events
from craniodrill.systems.supervisor import DONE, DRILLING, REASONS

STEP = 0.005  # s, both sides advance in these steps (the command period)
KINEMATICS = make_arm_plant()


def _scenario(*overrides: str):
    return load_scenario(overrides=["simulation.progress=false", "perception.mode=image",
                                    "perception.image_threads=1", *overrides])


class ScriptedLab:
    """The lab's publishers as a script on real LCM messages: arm status at 200 Hz, force at
    128 Hz, camera at 30 Hz, each stamped with the lab's clock; from ``fault_at`` on, the
    named fault."""

    def __init__(self, lcm: DrakeLcm, q: np.ndarray, fault: str = "", fault_at: float = 0.6,
                 q_rate: np.ndarray | None = None, force_clock_lag: float = 0.0):
        self.lcm, self.q, self.fault, self.fault_at = lcm, np.asarray(q), fault, fault_at
        # The arm moves at q_rate; the force sensor's clock runs force_clock_lag behind.
        self.q_rate = np.zeros(8) if q_rate is None else np.asarray(q_rate)
        self.force_clock_lag = force_clock_lag
        self.next = {"status": 0.0, "force": 0.0, "camera": 0.0}
        self.frame = np.full((480, 640, 3), 90, np.uint8)
        self.last_status_utime = 0

    def publish_until(self, t: float) -> None:
        faulty = t >= self.fault_at
        for stream, period in (("status", 0.005), ("force", 1 / 128), ("camera", 1 / 30)):
            while self.next[stream] <= t:
                when = self.next[stream]
                self._publish(stream, when, faulty and when >= self.fault_at)
                self.next[stream] += period

    def _publish(self, stream: str, t: float, faulty: bool) -> None:
        fault = self.fault if faulty else ""
        if stream == "status" and fault != "arm_silent":
            message = lcmt_iiwa_status()
            message.utime = int(t * 1e6) if fault != "arm_backwards" else 1000
            n = 7 if fault == "arm_joints" else 8
            q = (self.q + self.q_rate * t)[:n]
            if fault == "arm_nan":
                q[2] = np.nan
            message.num_joints = n
            for field in ("joint_position_measured", "joint_position_commanded",
                          "joint_position_ipo"):
                setattr(message, field, list(q))
            for field in ("joint_velocity_estimated", "joint_torque_measured",
                          "joint_torque_commanded", "joint_torque_external"):
                setattr(message, field, [0.0] * n)
            self.lcm.Publish("ARM8_STATUS", message.encode())
        elif stream == "force" and fault != "force_silent":
            message = lcmt_force_torque()
            message.timestamp = int((t - self.force_clock_lag) * 1e6)
            message.fx, message.fy = 0.001 * np.sin(200 * t), 0.0
            message.fz = np.nan if fault == "force_nan" else -0.01
            self.lcm.Publish("FORCE_SENSOR", message.encode())
        elif stream == "camera" and fault != "camera_silent":
            self.lcm.Publish("CAMERA", encode_image_array(self.frame, int(t * 1e6)).encode())
        if stream == "status" and fault == "drill_stop":
            self.lcm.Publish("DRILL_STOP", b"stop")  # any message, any type
            self.fault = ""


def _start_posture(scenario) -> np.ndarray:
    return trial_start(scenario, make_specimen_model(scenario)).q


def _subscribe(lcm: DrakeLcm, channel: str) -> list[bytes]:
    received: list[bytes] = []
    lcm.Subscribe(channel, received.append)
    return received


def test_start_up_without_a_robot_driver_names_the_channel():
    lcm = DrakeLcm("memq://")
    with pytest.raises(HardwareError, match=r"ARM8_STATUS: no arm status within 0\.2 s on memq"):
        wait_for_arm_status(lcm, "ARM8_STATUS", 0.2)


def test_start_up_rejects_a_status_with_the_wrong_joint_count():
    scenario = _scenario()
    lcm = DrakeLcm("memq://")
    lab = ScriptedLab(lcm, _start_posture(scenario), fault="arm_joints", fault_at=0.0)
    with pytest.raises(HardwareError, match="ARM8_STATUS: status has 7 joints, the arm has 8"):
        wait_for_arm_status(lcm, "ARM8_STATUS", 1.0, pump=lambda: lab.publish_until(0.01))


def test_the_lab_has_no_ground_truth_for_oracle_mode():
    scenario = load_scenario(overrides=["perception.mode=oracle"])
    lcm = DrakeLcm("memq://")
    lab = ScriptedLab(lcm, _start_posture(scenario))
    with pytest.raises(ScenarioError, match="perception.mode: oracle"):
        HardwareRun(scenario, lcm, pump=lambda: lab.publish_until(0.01))


def _run_with_lab(scenario, lab: ScriptedLab, duration: float, **kwargs) -> HardwareRun:
    clock = {"t": 0.0}

    def pump() -> None:
        lab.publish_until(clock["t"])
        clock["t"] += STEP

    run = HardwareRun(scenario, lab.lcm, pump=pump, **kwargs)
    t0 = clock["t"]
    for k in range(1, int(round(duration / STEP)) + 1):
        lab.publish_until(t0 + k * STEP)
        run.step_to(k * STEP)
    return run


FAULTS = {
    "arm_joints": "arm_status_invalid",
    "arm_nan": "non_finite_input",
    "arm_silent": "stale_arm",
    "arm_backwards": "arm_time_backwards",
    "force_nan": "non_finite_input",
    "force_silent": "stale_force",
    "camera_silent": "camera_lost",
    "drill_stop": "e_stop",
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_each_input_fault_ends_in_a_protective_stop_with_its_reason(fault):
    scenario = _scenario()
    lcm = DrakeLcm("memq://")
    q0 = _start_posture(scenario)
    status_messages = _subscribe(lcm, "DRILL_STATUS")
    commands = _subscribe(lcm, "ARM8_COMMAND")
    lab = ScriptedLab(lcm, q0, fault=fault, fault_at=0.6)
    run = _run_with_lab(scenario, lab, 1.3)
    status = run.status()
    assert REASONS[int(status[1])] == FAULTS[fault]
    assert int(status[0]) != DRILLING
    assert 0.6 <= status[3] <= 0.6 + scenario.hardware.camera_lost_after_s + 0.05
    last = read_status(lcmt_drake_signal.decode(status_messages[-1]))
    assert last["reason_name"] == FAULTS[fault] and last["state_name"] == "retracting"
    sent = np.array([lcmt_iiwa_command.decode(data).joint_position for data in commands])
    assert sent.shape[1] == 8 and np.all(np.isfinite(sent))


def test_no_fault_while_the_lab_is_healthy():
    scenario = _scenario()
    lcm = DrakeLcm("memq://")
    lab = ScriptedLab(lcm, _start_posture(scenario))
    run = _run_with_lab(scenario, lab, 2.5)  # past the start-up grace
    status = run.status()
    assert int(status[0]) == DRILLING and REASONS[int(status[1])] == "none"
    skew = run.skews[-1]
    assert abs(skew[0]) < 0.01 and abs(skew[1]) < 0.04  # one sample period each


def _emulated(scenario, duration: float, dry_run: bool = False, out_dir=None):
    lcm = DrakeLcm("memq://")
    commands = _subscribe(lcm, "ARM8_COMMAND")
    emulator, run = run_stepped_pair(scenario, duration, lcm, out_dir=out_dir,
                                     dry_run=dry_run, step_s=STEP)
    return emulator, run, commands


def test_controller_and_emulator_stepped_together_over_lcm(tmp_path):
    scenario = _scenario()
    emulator, run, commands = _emulated(scenario, 3.0, out_dir=tmp_path)
    assert int(run.status()[0]) == DRILLING and REASONS[int(run.status()[1])] == "none"
    # The arm follows the controller: the tip has gone a good way round the circle.
    station = emulator.emulator.trial.station
    q_emulated = station.GetOutputPort("arm.position_measured").Eval(
        station.GetMyContextFromRoot(emulator.root))
    tip = tip_pose(KINEMATICS, q_emulated).translation()
    start_tip = tip_pose(KINEMATICS, run.q_start).translation()
    travelled = np.linalg.norm(tip[:2] - start_tip[:2])
    assert travelled > 1.5e-3  # 1.57 mm/s along the circle, less the start-up
    np.testing.assert_allclose(run.scenario.planner.center, [0.0, 0.0], atol=1e-6)
    # What the controller measures is what the emulator's arm does, a status period late.
    q_controller = run.hardware.trial.station.GetOutputPort("arm.position_measured").Eval(
        run.hardware.trial.station.GetMyContextFromRoot(run.root))
    np.testing.assert_allclose(q_controller, q_emulated, atol=2e-4)
    assert len(commands) > 500  # 200 Hz
    assert emulator.last_status is not None and emulator.last_status["state_name"] == "drilling"
    # Every channel is in the all-channel log.
    log = lcm_python.EventLog(str(tmp_path / ALL_CHANNELS_LOG), "r")
    channels = {event.channel for event in iter(log.read_next_event, None)}
    log.close()
    assert {"ARM8_STATUS", "ARM8_COMMAND", "FORCE_SENSOR", "CAMERA", "DRILL_STATUS"} <= channels
    # And the controller's own signals, as a simulated run writes them.
    signals = read_signal_log(tmp_path / SIGNAL_LOG)
    assert {"q", "q_cmd", "tip", "force", "status", "c", "c_image"} <= set(signals)
    assert "c_true" not in signals  # no ground truth on the controller's side
    # The timing probe follows each image update through the staged chain: fusion
    # +1 ms, z_planner +2, spline +3, IK +4, the gate at the next 5 ms tick, and the
    # command publish after it, 10 ms after the update.
    probe = run.hardware.timing
    assert run.summary()["frame_lock"] == "stepped"
    update_times = [t for _, _, t in probe.image_done]
    assert len(update_times) >= 25
    np.testing.assert_allclose(np.diff(update_times), 0.1, atol=1e-9)
    for t in update_times:
        assert probe.publish_index(t) == round((t + 0.010) / probe.command_period)
    events = loop_events(probe)
    sent = [(update[0], update[3]) for update in events["image_updates"]]
    assert all(left is not None and left >= done for done, left in sent[:-1])


def test_a_dry_run_never_commands_motion():
    scenario = _scenario()
    emulator, run, commands = _emulated(scenario, 1.5, dry_run=True)
    sent = np.array([lcmt_iiwa_command.decode(data).joint_position for data in commands])
    np.testing.assert_array_equal(sent, np.tile(run.q_start, (len(sent), 1)))
    assert run.summary()["dry_run"] and not run.summary()["success"]
    assert int(run.status()[0]) != DONE


def test_force_and_frames_get_the_tip_pose_at_their_own_timestamps():
    """The stage moves the arm while the force sensor's stamps run 40 ms behind: the
    force branch gets the tip where it was 40 ms ago, the latest status does not."""
    scenario = _scenario()
    lcm = DrakeLcm("memq://")
    q0 = _start_posture(scenario)
    rate = np.zeros(8)
    rate[1] = 0.002  # m/s on the linear stage
    lab = ScriptedLab(lcm, q0, q_rate=rate, force_clock_lag=0.04)
    run = _run_with_lab(scenario, lab, 1.0, dry_run=True)
    station = run.hardware.trial.station
    context = station.GetMyContextFromRoot(run.root)
    latest = station.GetOutputPort("arm.tool_pose").Eval(context).translation()
    at_force = station.GetOutputPort("force_sensor.tool_pose").Eval(context).translation()
    force_stamp = run.hardware.trial.station.GetSubsystemByName("force_sensor").GetOutputPort(
        "force_time").Eval(run.hardware.trial.station.GetSubsystemByName(
            "force_sensor").GetMyContextFromRoot(run.root))[0]
    expected = tip_pose(KINEMATICS, q0 + rate * force_stamp).translation()
    np.testing.assert_allclose(at_force, expected, atol=2e-7)
    assert np.linalg.norm(latest - at_force) > 5e-5  # 40 ms of motion apart
    gap = station.GetOutputPort("station.alignment_gap").Eval(context)
    assert gap[1] == 0.0  # the force stamp lies inside the status history
    skew = station.GetOutputPort("station.skew").Eval(context)
    assert skew[0] == pytest.approx(-0.04, abs=0.01)
    # The force branch is told the time its pose is for: here the force stamp itself.
    assert station.GetOutputPort("force_sensor.sample_time").Eval(context)[0] == force_stamp


def test_a_force_sample_newer_than_every_status_gets_the_newest_pose_and_its_time():
    scenario = _scenario()
    lcm = DrakeLcm("memq://")
    lab = ScriptedLab(lcm, _start_posture(scenario), force_clock_lag=-0.04)  # 40 ms ahead
    run = _run_with_lab(scenario, lab, 1.0, dry_run=True)
    station = run.hardware.trial.station
    context = station.GetMyContextFromRoot(run.root)
    receiver = station.GetSubsystemByName("arm.status_receiver")
    arm_time = receiver.GetOutputPort("arm_time").Eval(
        receiver.GetMyContextFromRoot(run.root))[0]
    # The newest status in the alignment's history: at most one status (5 ms) behind the
    # receiver, which the history reads a step later.
    newest = station.GetSubsystemByName("time_alignment").rows(
        station.GetSubsystemByName("time_alignment").GetMyContextFromRoot(run.root))[-1, 0]
    assert station.GetOutputPort("force_sensor.sample_time").Eval(context)[0] == newest
    assert arm_time - 0.0051 <= newest <= arm_time
    assert station.GetOutputPort("station.alignment_gap").Eval(context)[1] > 0.03


def test_a_full_trial_over_lcm_succeeds_by_the_emulators_ground_truth():
    """The full system (image + force, plane fitting) on the default egg, the controller
    and the emulator talking only over LCM: the controller meets its stop criterion and
    the emulator's ground truth judges the cut a success (the same seed and settings as
    the simulated full-system CI trial; the emulator's camera at 10 Hz for speed)."""
    scenario = load_scenario(overrides=[
        "simulation.progress=false", "perception.mode=image_force",
        "perception.image_completion_gain=1.0", "perception.image_threads=1",
        "hardware.camera_rate_hz=10"])
    # Done, the controller holds; the emulator ends the trial on DRILL_STATUS "done".
    emulator, run = run_stepped_pair(scenario, scenario.simulation.max_time_s, step_s=STEP,
                                     until_done=True)
    controller, truth = run.summary(), emulator.summary()
    assert controller["outcome"] == "criterion_met", controller
    assert truth["stop_reason"] == "completed" and truth["outcome"] == "success", truth
    assert truth["max_membrane_depth_um"] < 30.0
    assert abs(controller["skew_force_s_median"]) < 0.01


def test_jogging_moves_the_emulated_tip_by_tool_frame_steps():
    from craniodrill.hardware.jog import JogSession

    scenario = _scenario("hardware.jog_step_m=0.0002")
    lcm = DrakeLcm("memq://")
    emulator = EmulatorRun(scenario, lcm)
    session = JogSession(scenario, lcm,
                         pump=lambda: emulator.step_to(emulator.root.get_time() + STEP))
    station = emulator.emulator.trial.station

    def emulated_tip() -> np.ndarray:
        for _ in range(100):  # let the servo settle
            emulator.step_to(emulator.root.get_time() + STEP)
        q = station.GetOutputPort("arm.position_measured").Eval(
            station.GetMyContextFromRoot(emulator.root))
        return tip_pose(KINEMATICS, q).translation()

    start = emulated_tip()
    assert "tip at" in session.press("r")  # up: against the tool axis, which points down
    np.testing.assert_allclose(emulated_tip() - start, [0.0, 0.0, 2e-4], atol=5e-6)
    assert session.press("+") == "step 400 um"
    session.press("w")  # along the tool's x: horizontal, as the tool points down
    moved = emulated_tip() - start
    assert np.linalg.norm(moved[:2]) == pytest.approx(4e-4, abs=5e-6)
    assert moved[2] == pytest.approx(2e-4, abs=5e-6)
    assert session.press("x").startswith("refused: key 'x'")


def test_the_camera_captured_in_process_from_a_video_file(tmp_path):
    """``hardware.camera_source: capture``: OpenCV reads the camera (here a video file);
    frames are scaled to the network's input and the camera is never lost while they
    come."""
    import cv2

    video = tmp_path / "microscope.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (1280, 960))
    for k in range(90):
        frame = np.zeros((960, 1280, 3), np.uint8)
        frame[:, :, 2] = 40 + k  # red rises frame by frame (BGR in OpenCV)
        writer.write(frame)
    writer.release()
    scenario = _scenario("hardware.camera_source=capture", f"hardware.capture_device={video}")
    lcm = DrakeLcm("memq://")
    lab = ScriptedLab(lcm, _start_posture(scenario))
    run = _run_with_lab(scenario, lab, 2.5)
    assert REASONS[int(run.status()[1])] == "none"  # frames kept coming: no camera_lost
    camera = run.hardware.trial.station.GetSubsystemByName("camera")
    frame = camera.GetOutputPort("rgb_image").Eval(camera.GetMyContextFromRoot(run.root))
    assert frame.shape == (480, 640, 3)
    assert frame[:, :, 0].mean() > 40 + 60 and frame[:, :, 2].mean() < 5  # RGB, late frame


def test_a_capture_device_that_cannot_be_opened_is_named(tmp_path):
    from craniodrill.hardware.video_capture import CaptureError, open_capture

    with pytest.raises(CaptureError, match="hardware.capture_device: cannot open '.*nothing"):
        open_capture(str(tmp_path / "nothing.avi"))


def test_channel_suffix_applies_to_every_channel():
    """lcm.channel_suffix: two rigs on one network keep apart; the controller listens and
    talks on the suffixed channels only."""
    scenario = _scenario("lcm.channel_suffix=_RIG2")
    lcm = DrakeLcm("memq://")
    with pytest.raises(HardwareError, match="ARM8_STATUS_RIG2: no arm status"):
        wait_for_arm_status(lcm, "ARM8_STATUS" + scenario.lcm.channel_suffix, 0.1)
    emulator = EmulatorRun(scenario, lcm)
    commands, plain = _subscribe(lcm, "ARM8_COMMAND_RIG2"), _subscribe(lcm, "ARM8_COMMAND")
    statuses = _subscribe(lcm, "DRILL_STATUS_RIG2")
    run = HardwareRun(scenario, lcm,
                      pump=lambda: emulator.step_to(emulator.root.get_time() + STEP))
    offset = emulator.root.get_time()
    for k in range(1, 101):
        emulator.step_to(offset + k * STEP)
        run.step_to(k * STEP)
    assert len(commands) >= 90 and not plain and statuses


def test_the_emulator_notices_when_the_controller_goes_away():
    scenario = _scenario()
    emulator, run, _ = _emulated(scenario, 1.0)
    assert emulator.last_command_at is not None and not emulator.controller_lost()
    t = emulator.root.get_time()
    for k in range(1, 56):  # as sim-driver steps: 0.1 s at a time
        emulator.step_to(t + 0.1 * k)
        assert emulator.controller_lost() == (k > 51), k  # no command for more than 5 s
    assert emulator.controller_lost() and emulator.summary()["outcome"] == "timeout"
    assert emulator.summary()["controller_lost"]
