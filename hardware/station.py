"""The hardware station: the lab's arm and force sensor over LCM, behind the same port
names as the simulated station (see ``craniodrill.diagrams.station``).

Channels (DESIGN.md, suffix from ``lcm.channel_suffix``): ``ARM8_STATUS``
(``lcmt_iiwa_status``, 8 joints) in, ``ARM8_COMMAND`` (``lcmt_iiwa_command``, position
only) out, ``FORCE_SENSOR`` (``lcmt_force_torque``) in. Uses Drake's own
``IiwaStatusReceiver`` / ``IiwaCommandSender`` with ``num_joints = 8``.

This is the foundation's part of the hardware issue: ports, channels and types. Start-up
checks, validation, the camera, time alignment and the emulator arrive with that issue.
"""

from __future__ import annotations

import numpy as np
from drake import lcmt_force_torque, lcmt_iiwa_command, lcmt_iiwa_status
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm
from pydrake.manipulation import IiwaCommandSender, IiwaControlMode, IiwaStatusReceiver
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.workcell import NUM_ARM_JOINTS

ARM_STATUS_CHANNEL = "ARM8_STATUS"
ARM_COMMAND_CHANNEL = "ARM8_COMMAND"
FORCE_SENSOR_CHANNEL = "FORCE_SENSOR"
COMMAND_PUBLISH_PERIOD = 0.005  # s: the arm driver expects commands at 200 Hz


class ForceTorqueReceiver(LeafSystem):
    """Unpacks ``lcmt_force_torque`` into the force on the specimen.

    .. pydrake_system::

        name: force_receiver
        input_ports:
        - lcmt_force_torque
        output_ports:
        - force

    ``force``: 3, N, force on the specimen in F_R (the publisher applies tare and
    calibration, so the message is already in F_R).
    """

    def __init__(self):
        super().__init__()
        self.DeclareAbstractInputPort("lcmt_force_torque", AbstractValue.Make(lcmt_force_torque()))
        self.DeclareVectorOutputPort("force", 3, self._calc_force)

    def _calc_force(self, context, output) -> None:
        message = self.get_input_port(0).Eval(context)
        output.SetFromVector(np.array([message.fx, message.fy, message.fz], dtype=float))


def make_hardware_station(scenario: Scenario, lcm: DrakeLcm | None = None) -> Diagram:
    """The hardware station Diagram (named ``station``) on ``lcm`` (default: a DrakeLcm on
    ``scenario.lcm.url``)."""
    from craniodrill.diagrams.station import ToolPose

    suffix = scenario.lcm.channel_suffix
    lcm = lcm if lcm is not None else DrakeLcm(scenario.lcm.url)
    builder = DiagramBuilder()
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))

    status_subscriber = builder.AddNamedSystem(
        "arm.status_subscriber",
        LcmSubscriberSystem.Make(
            ARM_STATUS_CHANNEL + suffix, lcmt_iiwa_status, lcm, use_cpp_serializer=True
        ),
    )
    status = builder.AddNamedSystem("arm.status_receiver", IiwaStatusReceiver(NUM_ARM_JOINTS))
    builder.Connect(status_subscriber.get_output_port(), status.get_input_port())
    builder.ExportOutput(status.get_position_measured_output_port(), "arm.position_measured")
    builder.ExportOutput(status.get_velocity_estimated_output_port(), "arm.velocity_estimated")

    tool_pose = builder.AddNamedSystem("arm.tool_pose_calculator", ToolPose())
    builder.Connect(status.get_position_measured_output_port(), tool_pose.get_input_port(0))
    builder.ExportOutput(tool_pose.get_output_port(0), "arm.tool_pose")

    sender = builder.AddNamedSystem(
        "arm.command_sender", IiwaCommandSender(NUM_ARM_JOINTS, IiwaControlMode.kPositionOnly)
    )
    builder.ExportInput(sender.get_position_input_port(), "arm.position_commanded")
    command_publisher = builder.AddNamedSystem(
        "arm.command_publisher",
        LcmPublisherSystem.Make(
            ARM_COMMAND_CHANNEL + suffix,
            lcmt_iiwa_command,
            lcm,
            publish_period=COMMAND_PUBLISH_PERIOD,
            use_cpp_serializer=True,
        ),
    )
    builder.Connect(sender.get_output_port(), command_publisher.get_input_port())

    force_subscriber = builder.AddNamedSystem(
        "force_sensor.subscriber",
        LcmSubscriberSystem.Make(FORCE_SENSOR_CHANNEL + suffix, lcmt_force_torque, lcm),
    )
    force = builder.AddNamedSystem("force_sensor", ForceTorqueReceiver())
    builder.Connect(force_subscriber.get_output_port(), force.get_input_port(0))
    builder.ExportOutput(force.get_output_port(0), "force_sensor.force")

    station = builder.Build()
    station.set_name("station")
    return station
