"""The hardware station: the lab's arm, force sensor and camera over LCM, behind the same
port names as the simulated station (see ``craniodrill.diagrams.station``).

Channels (DESIGN.md, suffix from ``lcm.channel_suffix``): ``ARM8_STATUS``
(``lcmt_iiwa_status``, 8 joints) in, ``ARM8_COMMAND`` (``lcmt_iiwa_command``, position
only, Drake's ``IiwaCommandSender`` with ``num_joints = 8``) out, ``FORCE_SENSOR``
(``lcmt_force_torque``) in, ``CAMERA`` (``lcmt_image_array``) in, unless
``hardware.camera_source: capture`` reads the camera in-process with OpenCV.

Why the status is not read with Drake's ``IiwaStatusReceiver``: given a status with the
wrong joint count it ends the process (a failed ``DRAKE_DEMAND``, not an exception),
and the lab needs a protective stop instead. ``ArmStatusReceiver`` reads the same
message, validates it first (``craniodrill.hardware.monitor``) and passes on only good
ones; the ``input_monitor`` latches any fault for the supervisor.

.. pydrake_system::

    name: station
    input_ports:
    - arm.position_commanded
    output_ports:
    - arm.position_measured
    - arm.velocity_estimated
    - arm.tool_pose
    - arm.position_sent
    - force_sensor.force
    - force_sensor.sample_time
    - camera.rgb_image
    - camera.frame_time
    - station.fault
    - station.skew
    - camera.tool_pose
    - force_sensor.tool_pose
    - station.alignment_gap

``arm.position_sent``: what the command gate let out (8). ``camera.frame_time``: the
latest frame's own timestamp (1, s); ``force_sensor.sample_time``: the time
``force_sensor.tool_pose`` is for (the latest force sample's stamp, clamped into the
status history; 1, s). ``station.fault``: the input
monitor's latched fault (1, reason index, 0 = none); ``station.skew``: force − arm and
frame − arm timestamps (2, s). ``camera.tool_pose`` / ``force_sensor.tool_pose``: the tip
pose at the latest frame's / force sample's own timestamp (``time_alignment``);
``station.alignment_gap``: how far those stamps lay outside the status history (2, s).
"""

from __future__ import annotations

import numpy as np
from drake import lcmt_force_torque, lcmt_iiwa_command, lcmt_iiwa_status, lcmt_image_array
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.manipulation import IiwaCommandSender, IiwaControlMode
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.workcell import NUM_ARM_JOINTS, arm_joint_limits, make_arm_plant
from craniodrill.hardware.command_gate import CommandGate
from craniodrill.hardware.lcm_camera import CAMERA_CHANNEL, ImageArrayReceiver
from craniodrill.hardware.monitor import (
    InputMonitor,
    MonitorLimits,
    validate_arm_status,
    validate_force_sample,
)
from craniodrill.hardware.time_alignment import TimeAlignment
from craniodrill.systems.supervisor import REASON_INDEX

ARM_STATUS_CHANNEL = "ARM8_STATUS"
ARM_COMMAND_CHANNEL = "ARM8_COMMAND"
FORCE_SENSOR_CHANNEL = "FORCE_SENSOR"


class ArmStatusReceiver(LeafSystem):
    """Validates ``lcmt_iiwa_status`` messages and unpacks the good ones.

    .. pydrake_system::

        name: arm.status_receiver
        input_ports:
        - lcmt_iiwa_status
        output_ports:
        - position_measured
        - velocity_estimated
        - arm_time
        - arm_fault

    ``position_measured`` / ``velocity_estimated``: 8 (rad | m, rad/s | m/s) of the last
    good status, ``q_initial`` and zero before the first. ``arm_time``: 1, s, that
    status's ``utime`` (NaN before the first). ``arm_fault``: 1, the reason index of the
    first rejected message (0: none).
    """

    def __init__(self, q_initial, num_joints: int = NUM_ARM_JOINTS):
        super().__init__()
        self._joints = num_joints
        self._message = self.DeclareAbstractInputPort(
            "lcmt_iiwa_status", AbstractValue.Make(lcmt_iiwa_status())
        )
        q0 = np.asarray(q_initial, dtype=float)
        # [q (n), v (n), utime (us, NaN: none), fault]
        self._state = self.DeclareDiscreteState(np.r_[q0, np.zeros(num_joints), np.nan, 0.0])
        self.DeclarePerStepDiscreteUpdateEvent(self._update)
        n = num_joints
        self._output("position_measured", slice(0, n))
        self._output("velocity_estimated", slice(n, 2 * n))
        self.DeclareVectorOutputPort(
            "arm_time", 1, lambda context, output: output.SetFromVector(
                [self._x(context)[2 * n] * 1e-6]), prerequisites_of_calc={self.xd_ticket()})
        self._output("arm_fault", slice(2 * n + 1, 2 * n + 2))

    def _x(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state).value()

    def _output(self, name: str, part: slice) -> None:
        self.DeclareVectorOutputPort(
            name, part.stop - part.start,
            lambda context, output: output.SetFromVector(self._x(context)[part]),
            prerequisites_of_calc={self.xd_ticket()},
        )

    def _update(self, context, discrete_state) -> None:
        message = self._message.Eval(context)
        x = np.array(self._x(context))
        n = self._joints
        last_utime = None if np.isnan(x[2 * n]) else int(x[2 * n])
        if (message.num_joints == 0 and message.utime == 0) or message.utime == last_utime:
            return  # nothing received yet, or nothing new
        reason = validate_arm_status(
            message.num_joints, message.joint_position_measured,
            message.joint_velocity_estimated, message.utime, last_utime, n,
        )
        if reason != "none":
            if x[2 * n + 1] == 0:
                x[2 * n + 1] = REASON_INDEX[reason]
                discrete_state.get_mutable_vector(self._state).SetFromVector(x)
            return
        x[:n] = message.joint_position_measured
        x[n : 2 * n] = message.joint_velocity_estimated
        x[2 * n] = message.utime
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)


class ForceTorqueReceiver(LeafSystem):
    """Validates ``lcmt_force_torque`` samples and unpacks the good ones.

    .. pydrake_system::

        name: force_sensor
        input_ports:
        - lcmt_force_torque
        output_ports:
        - force
        - force_time
        - force_fault

    ``force``: 3, N, force on the specimen in F_R (the publisher applies tare and
    calibration, so the message is already in F_R) of the last good sample (zero before
    the first). ``force_time``: 1, s, its ``timestamp`` (us in the message; NaN before the
    first). ``force_fault``: 1, the reason index of the first rejected sample (0: none).
    """

    def __init__(self):
        super().__init__()
        self._message = self.DeclareAbstractInputPort(
            "lcmt_force_torque", AbstractValue.Make(lcmt_force_torque())
        )
        self._state = self.DeclareDiscreteState([0.0, 0.0, 0.0, np.nan, 0.0])
        self.DeclarePerStepDiscreteUpdateEvent(self._update)
        for name, part in (("force", slice(0, 3)), ("force_time", slice(3, 4)),
                           ("force_fault", slice(4, 5))):
            self.DeclareVectorOutputPort(
                name, part.stop - part.start,
                lambda context, output, part=part: output.SetFromVector(
                    context.get_discrete_state(self._state).value()[part]),
                prerequisites_of_calc={self.xd_ticket()},
            )

    def _update(self, context, discrete_state) -> None:
        message = self._message.Eval(context)
        x = np.array(context.get_discrete_state(self._state).value())
        stamp = message.timestamp * 1e-6
        if message.timestamp == 0 or stamp == x[3]:
            return
        force = np.array([message.fx, message.fy, message.fz], dtype=float)
        reason = validate_force_sample(force)
        if reason != "none":
            x[4] = x[4] or REASON_INDEX[reason]
        elif np.isnan(x[3]) or stamp > x[3]:
            x[:3], x[3] = force, stamp
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)


def make_hardware_station(
    scenario: Scenario,
    lcm: DrakeLcm | None = None,
    q_initial: np.ndarray | None = None,
    dry_run: bool = False,
    capture=None,
    streamer=None,
) -> Diagram:
    """The hardware station Diagram (named ``station``) on ``lcm`` (default: a DrakeLcm on
    ``scenario.lcm.url``). ``q_initial``: the posture measured at start-up (the command
    gate starts there; default: the home posture). ``dry_run``: the gate holds
    ``q_initial``. ``capture``: an opened ``cv2.VideoCapture`` for
    ``hardware.camera_source: capture`` (default: opens ``hardware.capture_device``).
    ``streamer``: a ``CommandStreamer`` that publishes the commands on its own thread (the
    real-time run); without one, Drake's ``IiwaCommandSender`` and an
    ``LcmPublisherSystem`` publish them from the diagram (stepped runs)."""
    from craniodrill.diagrams.station import ToolPose, home_posture

    config = scenario.hardware
    suffix = scenario.lcm.channel_suffix
    lcm = lcm if lcm is not None else DrakeLcm(scenario.lcm.url)
    kinematics = make_arm_plant()
    q_start = home_posture(scenario, kinematics) if q_initial is None else np.asarray(q_initial)
    builder = DiagramBuilder()
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))

    status_subscriber = builder.AddNamedSystem(
        "arm.status_subscriber",
        LcmSubscriberSystem.Make(ARM_STATUS_CHANNEL + suffix, lcmt_iiwa_status, lcm),
    )
    status = builder.AddNamedSystem("arm.status_receiver", ArmStatusReceiver(q_start))
    builder.Connect(status_subscriber.get_output_port(), status.get_input_port(0))
    builder.ExportOutput(status.GetOutputPort("position_measured"), "arm.position_measured")
    builder.ExportOutput(status.GetOutputPort("velocity_estimated"), "arm.velocity_estimated")

    tool_pose = builder.AddNamedSystem("arm.tool_pose_calculator", ToolPose(kinematics))
    builder.Connect(status.GetOutputPort("position_measured"), tool_pose.get_input_port(0))
    builder.ExportOutput(tool_pose.get_output_port(0), "arm.tool_pose")

    limits = arm_joint_limits(kinematics)
    gate = builder.AddNamedSystem(
        "arm.command_gate",
        CommandGate(q_start, limits.lower, limits.upper,
                    config.command_velocity_fraction * limits.velocity,
                    config.command_rate_hz, dry_run=dry_run),
    )
    builder.ExportInput(gate.get_input_port(0), "arm.position_commanded")
    builder.ExportOutput(gate.get_output_port(0), "arm.position_sent")
    if streamer is not None:
        from craniodrill.hardware.command_stream import CommandHandoff

        handoff = builder.AddNamedSystem("arm.command_handoff",
                                         CommandHandoff(streamer, NUM_ARM_JOINTS))
        builder.Connect(gate.get_output_port(0), handoff.get_input_port(0))
    else:
        sender = builder.AddNamedSystem(
            "arm.command_sender",
            IiwaCommandSender(NUM_ARM_JOINTS, IiwaControlMode.kPositionOnly),
        )
        builder.Connect(gate.get_output_port(0), sender.get_position_input_port())
        command_publisher = builder.AddNamedSystem(
            "arm.command_publisher",
            LcmPublisherSystem.Make(
                ARM_COMMAND_CHANNEL + suffix, lcmt_iiwa_command, lcm,
                publish_period=1.0 / config.command_rate_hz, use_cpp_serializer=True,
            ),
        )
        builder.Connect(sender.get_output_port(), command_publisher.get_input_port())

    force_subscriber = builder.AddNamedSystem(
        "force_sensor.subscriber",
        LcmSubscriberSystem.Make(FORCE_SENSOR_CHANNEL + suffix, lcmt_force_torque, lcm),
    )
    force = builder.AddNamedSystem("force_sensor", ForceTorqueReceiver())
    builder.Connect(force_subscriber.get_output_port(), force.get_input_port(0))
    builder.ExportOutput(force.GetOutputPort("force"), "force_sensor.force")

    camera_config = scenario.perception.camera
    if config.camera_source == "capture":
        from craniodrill.hardware.video_capture import VideoCaptureCamera, open_capture

        capture = capture if capture is not None else open_capture(config.capture_device)
        camera = builder.AddNamedSystem(
            "camera", VideoCaptureCamera(capture, camera_config.width, camera_config.height,
                                         config.camera_rate_hz)
        )
    else:
        camera_subscriber = builder.AddNamedSystem(
            "camera.subscriber",
            LcmSubscriberSystem.Make(CAMERA_CHANNEL + suffix, lcmt_image_array, lcm),
        )
        camera = builder.AddNamedSystem(
            "camera", ImageArrayReceiver(camera_config.width, camera_config.height)
        )
        builder.Connect(camera_subscriber.get_output_port(), camera.get_input_port(0))
    builder.ExportOutput(camera.GetOutputPort("rgb_image"), "camera.rgb_image")
    builder.ExportOutput(camera.GetOutputPort("frame_time"), "camera.frame_time")

    monitor = builder.AddNamedSystem(
        "input_monitor",
        InputMonitor(
            MonitorLimits(config.arm_stale_after_s, config.force_stale_after_s,
                          config.camera_lost_after_s, config.startup_grace_s),
            config.monitor_rate_hz,
        ),
    )
    builder.Connect(status.GetOutputPort("arm_time"), monitor.GetInputPort("arm_time"))
    builder.Connect(status.GetOutputPort("arm_fault"), monitor.GetInputPort("arm_fault"))
    builder.Connect(force.GetOutputPort("force_time"), monitor.GetInputPort("force_time"))
    builder.Connect(force.GetOutputPort("force_fault"), monitor.GetInputPort("force_fault"))
    builder.Connect(camera.GetOutputPort("frame_time"), monitor.GetInputPort("frame_time"))
    builder.ExportOutput(monitor.GetOutputPort("fault"), "station.fault")
    builder.ExportOutput(monitor.GetOutputPort("skew"), "station.skew")

    alignment = builder.AddNamedSystem(
        "time_alignment", TimeAlignment(status_rate_hz=config.arm_status_rate_hz))
    builder.Connect(status.GetOutputPort("arm_time"), alignment.GetInputPort("arm_time"))
    builder.Connect(tool_pose.get_output_port(0), alignment.GetInputPort("tool_pose"))
    builder.Connect(camera.GetOutputPort("frame_time"), alignment.GetInputPort("frame_time"))
    builder.Connect(force.GetOutputPort("force_time"), alignment.GetInputPort("force_time"))
    builder.ExportOutput(alignment.GetOutputPort("tool_pose_at_frame"), "camera.tool_pose")
    builder.ExportOutput(alignment.GetOutputPort("tool_pose_at_force"), "force_sensor.tool_pose")
    builder.ExportOutput(alignment.GetOutputPort("pose_time_at_force"),
                         "force_sensor.sample_time")
    builder.ExportOutput(alignment.GetOutputPort("alignment_gap"), "station.alignment_gap")

    station = builder.Build()
    station.set_name("station")
    return station
