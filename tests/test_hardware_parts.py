"""The hardware issue's parts on hand-made cases: the command gate (properties), message
validation and freshness, the camera and status messages, the start from the jogged pose."""

from __future__ import annotations

import numpy as np
import pytest
from drake import lcmt_image, lcmt_image_array
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from craniodrill.diagrams.hardware_trial import start_from_measured_pose
from craniodrill.diagrams.scenario import load_scenario
from craniodrill.diagrams.trial import trial_start
from craniodrill.diagrams.workcell import arm_joint_limits, make_arm_plant
from craniodrill.diagrams.world import make_specimen_model
from craniodrill.hardware.command_gate import gate_command
from craniodrill.hardware.drill_status import read_status, status_message
from craniodrill.hardware.lcm_camera import (
    CameraMessageError,
    decode_image_array,
    encode_image_array,
)
from craniodrill.hardware.monitor import (
    Freshness,
    MonitorLimits,
    monitor_step,
    refresh,
    validate_arm_status,
    validate_force_sample,
)
from craniodrill.systems.supervisor import REASON_INDEX, REASONS

LIMITS = arm_joint_limits(make_arm_plant())
DT = 0.005
finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(request=arrays(float, 8, elements=finite), fraction=arrays(float, 8,
       elements=st.floats(0.0, 1.0)))
def test_gate_keeps_every_command_within_limits_and_speed(request, fraction):
    q_last = LIMITS.lower + fraction * LIMITS.span
    gated = gate_command(request, q_last, LIMITS.lower, LIMITS.upper, LIMITS.velocity, DT)
    assert np.all(gated >= LIMITS.lower) and np.all(gated <= LIMITS.upper)
    assert np.all(np.abs(gated - q_last) <= LIMITS.velocity * DT + 1e-12)


@settings(max_examples=200, deadline=None)
@given(fraction=arrays(float, 8, elements=st.floats(0.01, 0.99)),
       step=arrays(float, 8, elements=st.floats(-1.0, 1.0)))
def test_gate_passes_a_feasible_command_unchanged(fraction, step):
    q_last = LIMITS.lower + fraction * LIMITS.span
    request = np.clip(q_last + step * LIMITS.velocity * DT, LIMITS.lower, LIMITS.upper)
    gated = gate_command(request, q_last, LIMITS.lower, LIMITS.upper, LIMITS.velocity, DT)
    np.testing.assert_allclose(gated, request, atol=1e-15)


def test_gate_holds_on_a_non_finite_request_and_limits_a_jump():
    q_last = 0.5 * (LIMITS.lower + LIMITS.upper)
    request = q_last.copy()
    request[3] = np.nan
    np.testing.assert_array_equal(
        gate_command(request, q_last, LIMITS.lower, LIMITS.upper, LIMITS.velocity, DT), q_last)
    jump = q_last + 1.0
    gated = gate_command(jump, q_last, LIMITS.lower, LIMITS.upper, LIMITS.velocity, DT)
    np.testing.assert_allclose(gated - q_last, np.minimum(LIMITS.velocity * DT, 1.0))


def test_arm_status_validation_names_each_fault():
    q, v = np.zeros(8), np.zeros(8)
    assert validate_arm_status(8, q, v, 100, 50, 8) == "none"
    assert validate_arm_status(7, q[:7], v[:7], 100, 50, 8) == "arm_status_invalid"
    assert validate_arm_status(8, np.r_[q[:7], np.nan], v, 100, 50, 8) == "non_finite_input"
    assert validate_arm_status(8, q, np.r_[v[:7], np.inf], 100, 50, 8) == "non_finite_input"
    assert validate_arm_status(8, q, v, 40, 50, 8) == "arm_time_backwards"
    assert validate_arm_status(8, q, v, 40, None, 8) == "none"
    assert validate_force_sample([0.1, 0.0, -0.2]) == "none"
    assert validate_force_sample([0.1, np.nan, -0.2]) == "non_finite_input"


def test_freshness_is_judged_on_the_controllers_clock():
    limits = MonitorLimits(arm_stale_after=0.1, force_stale_after=0.1, camera_lost_after=0.5,
                           startup_grace=2.0)
    nothing = Freshness()
    # Nothing yet: allowed within the start-up grace, a fault after it.
    assert monitor_step(1.9, nothing, nothing, nothing, limits) == "none"
    assert monitor_step(2.1, nothing, nothing, nothing, limits) == "stale_arm"
    arm = refresh(Freshness(), 7.0, t=3.00)  # source clock 7.0 s, seen at 3.00 s
    assert refresh(arm, 7.0, t=3.05) is arm  # the same stamp again is not new
    force = refresh(Freshness(), 7.01, t=3.00)
    camera = refresh(Freshness(), 6.9, t=3.00)
    assert monitor_step(3.09, arm, force, camera, limits) == "none"
    assert monitor_step(3.11, arm, force, camera, limits) == "stale_arm"
    arm = refresh(arm, 7.1, t=3.10)
    assert monitor_step(3.11, arm, force, camera, limits) == "stale_force"
    force = refresh(force, 7.11, t=3.10)
    assert monitor_step(3.49, arm, force, camera, limits) == "stale_arm"  # arm again first
    arm, force = refresh(arm, 7.5, 3.49), refresh(force, 7.5, 3.49)
    assert monitor_step(3.51, arm, force, camera, limits) == "camera_lost"
    assert monitor_step(3.51, arm, force, None, limits) == "none"  # no camera check


@pytest.mark.parametrize("compression", ["none", "zlib"])
def test_camera_message_round_trip(compression):
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    message = lcmt_image_array.decode(encode_image_array(rgb, 1_234_567, compression).encode())
    decoded, utime = decode_image_array(message)
    np.testing.assert_array_equal(decoded, rgb)
    assert utime == 1_234_567


def test_jpeg_camera_message_is_small_and_close():
    y, x = np.mgrid[0:480, 0:640]
    rgb = np.stack([x % 256, y % 256, (x + y) % 256], axis=2).astype(np.uint8)
    message = encode_image_array(rgb, 7, "jpeg", jpeg_quality=95)
    assert message.images[0].size < 0.2 * rgb.size
    decoded, utime = decode_image_array(lcmt_image_array.decode(message.encode()))
    assert utime == 7 and decoded.shape == rgb.shape
    assert np.mean(np.abs(decoded.astype(int) - rgb)) < 3.0


def test_camera_message_in_bgra_with_padded_rows():
    rgb = np.random.default_rng(1).integers(0, 255, (4, 5, 3), dtype=np.uint8)
    bgra = np.concatenate([rgb[:, :, ::-1], np.full((4, 5, 1), 255, np.uint8)], axis=2)
    padded = np.zeros((4, 24), np.uint8)  # stride 24 > 5 * 4
    padded[:, :20] = bgra.reshape(4, 20)
    message = encode_image_array(rgb, 5)
    image = message.images[0]
    image.pixel_format, image.row_stride = lcmt_image.PIXEL_FORMAT_BGRA, 24
    image.data, image.size = padded.tobytes(), padded.size
    decoded, _ = decode_image_array(message)
    np.testing.assert_array_equal(decoded, rgb)


def test_unreadable_camera_message_names_the_channel_and_field():
    message = encode_image_array(np.zeros((4, 5, 3), np.uint8), 5)
    message.images[0].pixel_format = lcmt_image.PIXEL_FORMAT_GRAY
    with pytest.raises(CameraMessageError, match="CAMERA: pixel_format"):
        decode_image_array(message)
    message = encode_image_array(np.zeros((4, 5, 3), np.uint8), 5)
    message.images[0].data = message.images[0].data[:-1]
    with pytest.raises(CameraMessageError, match="CAMERA: 59 bytes"):
        decode_image_array(message)


def test_drill_status_message_names_every_value():
    c = np.linspace(0.0, 1.0, 320)
    status = [1.0, REASON_INDEX["stale_force"], 0.25, 12.5]
    values = read_status(status_message(3.0, status, c, skew=(0.002, -0.01)))
    assert values["state_name"] == "retracting"
    assert values["reason_name"] == "stale_force" == REASONS[int(values["reason"])]
    assert values["progress"] == 0.25 and values["drilling_ended_s"] == 12.5
    assert values["skew_force_s"] == 0.002 and values["skew_camera_s"] == -0.01
    assert values["c_000"] == 0.0 and values["c_319"] == 1.0


def test_the_jogged_start_gives_back_the_simulated_circle():
    """The emulator's arm starts where an operator would put it; the controller's start
    from that measured pose finds the same circle centre and start height."""
    scenario = load_scenario(overrides=["planner.center=[0.001, -0.0005]"])
    start = trial_start(scenario, make_specimen_model(scenario))
    derived, hardware_start = start_from_measured_pose(scenario, start.q)
    np.testing.assert_allclose(derived.planner.center, [0.001, -0.0005], atol=1e-7)
    assert hardware_start.z_start == pytest.approx(start.z_start, abs=1e-7)
    assert hardware_start.phi_start == start.phi_start


def test_pose_at_interpolates_between_statuses_and_reports_the_gap():
    from pydrake.math import RigidTransform, RotationMatrix

    from craniodrill.hardware.time_alignment import pose_at, pose_row

    turned = RotationMatrix.MakeZRotation(0.1)
    rows = np.array([pose_row(1.00, RigidTransform([0.0, 0.0, 0.1])),
                     pose_row(1.01, RigidTransform(turned, [0.001, -0.002, 0.1])),
                     pose_row(1.02, RigidTransform(turned, [0.002, -0.002, 0.1]))])
    pose, gap = pose_at(rows, 1.0025)  # a quarter of the way to the second status
    np.testing.assert_allclose(pose.translation(), [0.00025, -0.0005, 0.1], atol=1e-12)
    assert gap == 0.0 and pose.rotation().IsExactlyIdentity()  # the nearer status's
    pose, _ = pose_at(rows, 1.008)
    np.testing.assert_allclose(pose.rotation().matrix(), turned.matrix())
    pose, gap = pose_at(rows, 1.05)  # newer than every status: the latest, 30 ms out
    np.testing.assert_allclose(pose.translation(), [0.002, -0.002, 0.1])
    assert gap == pytest.approx(0.03)
    pose, gap = pose_at(rows, 0.9)
    assert gap == pytest.approx(0.1) and pose.translation()[0] == 0.0
    pose, gap = pose_at(rows[:0], 1.0)
    assert pose is None and np.isnan(gap)


def test_force_window_descent_speed_over_the_samples_own_stamps():
    """Aligned by timestamp, consecutive force samples need not be one tick apart: v_z is
    the height change over their stamps' interval, and a tick without a new sample
    repeats the last v_z instead of reading a standstill."""
    from craniodrill.systems.force_completion import ForceFeatureWindow

    window = ForceFeatureWindow(window=8, rate_hz=20.0)
    force = np.zeros(3)
    for stamp, z in ((10.00, 0.0), (10.04, 4e-6), (10.10, 7e-6), (10.10, 7e-6)):
        window.push(force, np.array([0.0, 0.0, z]), sample_time=stamp)
    np.testing.assert_allclose(window.rows()[:, 6], [0.0, 1e-4, 5e-5, 5e-5])
    plain = ForceFeatureWindow(window=8, rate_hz=20.0)  # the simulation's rule: one tick
    for z in (0.0, 4e-6, 7e-6):
        plain.push(force, np.array([0.0, 0.0, z]))
    np.testing.assert_allclose(plain.rows()[:, 6], [0.0, 8e-5, 6e-5])


def test_estimates_are_held_against_the_truth_on_the_emulators_clock(tmp_path):
    from drake import lcmt_iiwa_status

    from craniodrill.hardware.lcm_log import LcmLogWriter
    from craniodrill.hardware.log_reader import estimates_against_truth
    from craniodrill.systems.signal_logger import signal_channel

    wall_offset = 1_000.0  # the emulator started 1000 s after the epoch of this test
    with LcmLogWriter(tmp_path / "lcm_all.lcm") as log:
        for k in range(0, 50):  # status at 10 Hz on the emulator's clock
            t = 0.1 * k
            status = lcmt_iiwa_status()
            status.utime = int(t * 1e6)
            log.write(int((t + wall_offset + 0.002) * 1e6), "ARM8_STATUS", status.encode())
            c = np.full(4, t / 10.0)  # the estimate reads t / 10
            log.write(int((t + wall_offset + 0.003) * 1e6), "DRILL_STATUS",
                      status_message(t - 2.0, [0, 0, 0, np.nan], c).encode())
    with LcmLogWriter(tmp_path / "truth.lcm") as truth:
        for t in (1.0, 2.0, 3.0):
            signal = status_message(t, [0, 0, 0, 0], np.full(4, t / 20.0))
            signal.val, signal.coord = signal.val[6:], [str(i) for i in range(4)]
            signal.dim = 4
            truth.write(int(t * 1e6), signal_channel("c_true"), signal.encode())
    compared = estimates_against_truth(tmp_path / "lcm_all.lcm", tmp_path / "truth.lcm")
    np.testing.assert_allclose(compared["time"], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(compared["c_true"][:, 0], [0.05, 0.10, 0.15])
    np.testing.assert_allclose(compared["c"][:, 0], [0.1, 0.2, 0.3])  # the status of that time
