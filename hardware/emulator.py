"""The LCM hardware emulator (``craniodrill sim-driver``): the simulated station, specimen,
force sensor, camera and observer behind the lab's channels, at the lab's rates.

    ARM8_COMMAND  -> Drake's IiwaCommandReceiver -> simulated arm
    simulated arm -> Drake's IiwaStatusSender    -> ARM8_STATUS   (200 Hz)
    force sensor  -> lcmt_force_torque           -> FORCE_SENSOR  (128 Hz)
    camera        -> lcmt_image_array            -> CAMERA        (30 Hz)
    observer      -> any message                 -> DRILL_STOP    (on significant damage)
    DRILL_STATUS  -> the end of the trial (the controller's state ``done``)

The arm starts where an operator would have jogged it (``trial_start``: the tip just
above the highest point of the circle, at its first point), so the controller's
"start from the current tip pose" finds the same circle the simulation uses. At the end
the emulator judges the outcome from ground truth, which the controller never sees, and
writes ``summary.json`` with the keys ``simulate`` writes.
"""

from __future__ import annotations

import dataclasses as dc
import json
import time
from pathlib import Path

import numpy as np
from drake import (
    lcmt_drake_signal,
    lcmt_force_torque,
    lcmt_iiwa_command,
    lcmt_iiwa_status,
    lcmt_image_array,
)
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm, DrakeLcmInterface
from pydrake.manipulation import IiwaCommandReceiver, IiwaControlMode, IiwaStatusSender
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem
from pydrake.systems.primitives import ConstantVectorSource

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.workcell import NUM_ARM_JOINTS
from craniodrill.hardware.drill_status import (
    DRILL_STATUS_CHANNEL,
    DRILL_STOP_CHANNEL,
    read_status,
)
from craniodrill.hardware.lcm_camera import CAMERA_CHANNEL, ImageArraySender
from craniodrill.hardware.lcm_log import LcmLogWriter
from craniodrill.hardware.station import (
    ARM_COMMAND_CHANNEL,
    ARM_STATUS_CHANNEL,
    FORCE_SENSOR_CHANNEL,
)
from craniodrill.systems.signal_logger import PoseToVector, SignalLogger
from craniodrill.systems.supervisor import DONE

TRUTH_LOG = "truth.lcm"  # the emulator's ground-truth signals (read_signal_log reads it)
CONTROLLER_LOST_AFTER_S = 5.0  # no ARM8_COMMAND this long after the last: the run ends


class ForceTorqueSender(LeafSystem):
    """Packs the simulated force into ``lcmt_force_torque`` stamped with the time.

    .. pydrake_system::

        name: force_sender
        input_ports:
        - force
        output_ports:
        - lcmt_force_torque
    """

    def __init__(self):
        super().__init__()
        self._force = self.DeclareVectorInputPort("force", 3)
        self.DeclareAbstractOutputPort(
            "lcmt_force_torque", lambda: AbstractValue.Make(lcmt_force_torque()), self._calc
        )

    def _calc(self, context, output) -> None:
        message = lcmt_force_torque()
        message.timestamp = int(round(context.get_time() * 1e6))
        message.fx, message.fy, message.fz = (float(v) for v in self._force.Eval(context))
        output.set_value(message)


class ObserverStop(LeafSystem):
    """The simulated human's stop button: one message on DRILL_STOP when the observer
    sees significant membrane damage.

    .. pydrake_system::

        name: observer_stop
        input_ports:
        - intervened
    """

    def __init__(self, lcm: DrakeLcmInterface, channel: str):
        super().__init__()
        self._lcm, self._channel = lcm, channel
        self._intervened = self.DeclareVectorInputPort("intervened", 1)
        self.sent_at: float | None = None
        self.DeclarePerStepPublishEvent(self._publish)

    def _publish(self, context) -> None:
        if self.sent_at is None and self._intervened.Eval(context)[0] > 0.5:
            message = lcmt_drake_signal()
            message.timestamp = int(round(context.get_time() * 1e6))
            message.dim, message.val, message.coord = 1, [1.0], ["stop"]
            self._lcm.Publish(self._channel, message.encode())
            self.sent_at = context.get_time()


@dc.dataclass
class Emulator:
    diagram: Diagram
    trial: object  # the simulation's TrialDiagram parts: station, world, start
    status_subscriber: LcmSubscriberSystem
    observer_stop: ObserverStop
    command_receiver: IiwaCommandReceiver
    truth_log: LcmLogWriter | None = None


def emulator_scenario(scenario: Scenario) -> Scenario:
    """The scenario the emulator simulates: the camera always on, at the lab's rate."""
    camera = dc.replace(scenario.perception.camera, rate_hz=scenario.hardware.camera_rate_hz)
    perception = dc.replace(scenario.perception, camera=camera, camera_in_oracle=True)
    return dc.replace(scenario, perception=perception)


def build_emulator(scenario: Scenario, lcm: DrakeLcmInterface,
                   truth_log: Path | None = None) -> Emulator:
    """The emulator diagram on ``lcm`` (see the module docstring). ``truth_log``: where to
    write the ground truth as a signal log (``TRUTH_LOG`` in ``sim-driver``'s ``--out``):
    what no controller sees, for comparing a run's estimates afterwards."""
    from craniodrill.diagrams.station import make_station
    from craniodrill.diagrams.trial import TrialDiagram, trial_start
    from craniodrill.diagrams.world import add_world, make_specimen_model

    scenario = emulator_scenario(scenario)
    config = scenario.hardware
    suffix = scenario.lcm.channel_suffix
    model = make_specimen_model(scenario)
    start = trial_start(scenario, model)
    builder = DiagramBuilder()
    builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
    station = builder.AddSystem(make_station(scenario, q_initial=start.q))
    world = add_world(builder, scenario, station, model)

    command_subscriber = builder.AddNamedSystem(
        "arm.command_subscriber",
        LcmSubscriberSystem.Make(ARM_COMMAND_CHANNEL + suffix, lcmt_iiwa_command, lcm,
                                 use_cpp_serializer=True),
    )
    command = builder.AddNamedSystem(
        "arm.command_receiver", IiwaCommandReceiver(NUM_ARM_JOINTS, IiwaControlMode.kPositionOnly)
    )
    builder.Connect(command_subscriber.get_output_port(), command.GetInputPort("lcmt_iiwa_command"))
    builder.Connect(station.GetOutputPort("arm.position_measured"),
                    command.GetInputPort("position_measured"))
    builder.Connect(command.GetOutputPort("position"),
                    station.GetInputPort("arm.position_commanded"))

    status = builder.AddNamedSystem("arm.status_sender", IiwaStatusSender(NUM_ARM_JOINTS))
    builder.Connect(command.GetOutputPort("position"), status.GetInputPort("position_commanded"))
    builder.Connect(station.GetOutputPort("arm.position_measured"),
                    status.GetInputPort("position_measured"))
    builder.Connect(station.GetOutputPort("arm.velocity_estimated"),
                    status.GetInputPort("velocity_estimated"))
    no_torque = builder.AddNamedSystem("arm.zero_torque", ConstantVectorSource(
        np.zeros(NUM_ARM_JOINTS)))
    builder.Connect(no_torque.get_output_port(), status.GetInputPort("torque_commanded"))
    status_publisher = builder.AddNamedSystem(
        "arm.status_publisher",
        LcmPublisherSystem.Make(ARM_STATUS_CHANNEL + suffix, lcmt_iiwa_status, lcm,
                                publish_period=1.0 / config.arm_status_rate_hz,
                                use_cpp_serializer=True),
    )
    builder.Connect(status.get_output_port(), status_publisher.get_input_port())

    force = builder.AddNamedSystem("force_sender", ForceTorqueSender())
    builder.Connect(world.force_sensor.GetOutputPort("force"), force.get_input_port(0))
    force_publisher = builder.AddNamedSystem(
        "force_sensor.publisher",
        LcmPublisherSystem.Make(FORCE_SENSOR_CHANNEL + suffix, lcmt_force_torque, lcm,
                                publish_period=1.0 / scenario.force.rate_hz),
    )
    builder.Connect(force.get_output_port(0), force_publisher.get_input_port())

    camera_config = scenario.perception.camera
    camera = builder.AddNamedSystem(
        "camera_sender", ImageArraySender(camera_config.width, camera_config.height,
                                          config.camera_compression, config.camera_jpeg_quality)
    )
    builder.Connect(world.camera.GetOutputPort("rgb_image"), camera.get_input_port(0))
    camera_publisher = builder.AddNamedSystem(
        "camera.publisher",
        LcmPublisherSystem.Make(CAMERA_CHANNEL + suffix, lcmt_image_array, lcm,
                                publish_period=1.0 / config.camera_rate_hz),
    )
    builder.Connect(camera.get_output_port(0), camera_publisher.get_input_port())

    observer_stop = builder.AddNamedSystem(
        "observer_stop", ObserverStop(lcm, DRILL_STOP_CHANNEL + suffix)
    )
    builder.Connect(world.observer.GetOutputPort("intervened"), observer_stop.get_input_port(0))
    status_subscriber = builder.AddNamedSystem(
        "drill_status.subscriber",
        LcmSubscriberSystem.Make(DRILL_STATUS_CHANNEL + suffix, lcmt_drake_signal, lcm),
    )
    writer = None
    if truth_log is not None:
        writer = LcmLogWriter(truth_log)
        tip = builder.AddNamedSystem("tip_vector", PoseToVector())
        builder.Connect(station.GetOutputPort("arm.tool_pose"), tip.get_input_port())
        for name, signals, rate in (
            ("truth_logger", {
                "q": station.GetOutputPort("arm.position_measured"),
                "q_cmd": command.GetOutputPort("position"),
                "tip": tip.get_output_port(),
                "force": world.force_sensor.GetOutputPort("force"),
                "membrane_depth": world.specimen.GetOutputPort("membrane_depth"),
            }, 30.0),
            ("truth_profile_logger",
             {"c_true": world.specimen.GetOutputPort("completion_true")}, 2.0),
        ):
            logger = builder.AddNamedSystem(
                name, SignalLogger(writer, {k: p.size() for k, p in signals.items()}, rate))
            for key, port in signals.items():
                builder.Connect(port, logger.GetInputPort(key))
    diagram = builder.Build()
    diagram.set_name("sim_driver")
    trial = TrialDiagram(diagram, station, None, world, start)
    return Emulator(diagram, trial, status_subscriber, observer_stop, command, writer)


class EmulatorRun:
    """Steps an emulator; ``step_to(t)`` advances it, ``finished`` says when the
    controller reported ``done`` (or the observer stopped it), ``summary()`` judges."""

    def __init__(self, scenario: Scenario, lcm: DrakeLcmInterface, realtime: bool = False,
                 truth_log: Path | None = None):
        self.scenario = scenario
        self.emulator = build_emulator(scenario, lcm, truth_log)
        self.simulator = Simulator(self.emulator.diagram)
        if realtime:
            self.simulator.set_target_realtime_rate(1.0)
        self.root = self.simulator.get_context()
        self.simulator.Initialize()
        self._started = time.perf_counter()
        self.last_status: dict | None = None
        self.last_command_at: float | None = None  # emulator time of the newest command
        self._last_command_utime = 0.0

    def step_to(self, t: float) -> None:
        self.simulator.AdvanceTo(t)
        receiver = self.emulator.command_receiver
        utime = receiver.GetOutputPort("time").Eval(receiver.GetMyContextFromRoot(self.root))[0]
        if utime != self._last_command_utime:
            self._last_command_utime, self.last_command_at = utime, self.root.get_time()
        subscriber = self.emulator.status_subscriber
        message = subscriber.get_output_port().Eval(subscriber.GetMyContextFromRoot(self.root))
        if message.dim:
            self.last_status = read_status(message)

    @property
    def finished(self) -> bool:
        return self.last_status is not None and int(self.last_status["state"]) == DONE

    def controller_lost(self, after_s: float = CONTROLLER_LOST_AFTER_S) -> bool:
        """Commands came and then stopped for ``after_s`` (the controller went away)."""
        return (self.last_command_at is not None
                and self.root.get_time() - self.last_command_at > after_s)

    def summary(self) -> dict:
        """Ground truth at this moment, judged as the controller stopped (or ``timeout``)."""
        from craniodrill.diagrams.trial import ground_truth_summary

        status = self.last_status or {}
        reason = status.get("reason_name", "none")
        if self.emulator.observer_stop.sent_at is not None and reason == "e_stop":
            stopped_by = "observer"
        elif not self.finished or reason == "none":
            stopped_by = "timeout"
        else:
            stopped_by = "criterion" if reason == "completed" else "supervisor"
        specimen = self.emulator.trial.world.specimen
        ended = status.get("drilling_ended_s", np.nan)
        wall = time.perf_counter() - self._started
        return {
            **ground_truth_summary(
                self.scenario, specimen, specimen.GetMyContextFromRoot(self.root), stopped_by,
                drilling_time=ended if np.isfinite(ended) else self.root.get_time(),
                simulated_time=self.root.get_time(), wall_time=wall,
            ),
            "stop_reason": reason,
            "progress_at_stop": float(status.get("progress", np.nan)),
            "role": "sim-driver (ground truth)",
            "perception_mode": None,  # the controller's, which the emulator does not know
            "controller_lost": self.controller_lost(),
        }


def run_emulator(scenario: Scenario, lcm_url: str | None = None, out_dir: Path | None = None,
                 realtime: bool = True, on_status=None) -> dict:
    """``craniodrill sim-driver``: runs the emulator in real time until the controller
    reports done (plus a second for its last command), its commands stop for
    ``CONTROLLER_LOST_AFTER_S``, or ``simulation.max_time_s``; writes
    ``out_dir/summary.json``."""
    lcm = DrakeLcm(lcm_url or scenario.lcm.url)
    run = EmulatorRun(scenario, lcm, realtime=realtime,
                      truth_log=out_dir / TRUTH_LOG if out_dir is not None else None)
    end = scenario.simulation.max_time_s
    done_at = None
    while run.root.get_time() < end:
        run.step_to(min(end, run.root.get_time() + 0.1))
        if on_status is not None:
            on_status(run)
        if run.finished and done_at is None:
            done_at = run.root.get_time()
        if done_at is not None and run.root.get_time() >= done_at + 1.0:
            break
        if done_at is None and run.controller_lost():
            break  # judged as a timeout, with controller_lost in the summary
    summary = run.summary()
    if run.emulator.truth_log is not None:
        run.emulator.truth_log.close()
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
