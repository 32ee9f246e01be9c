"""A trial on the lab's arm: the same controller, the hardware station (``craniodrill
hardware``).

    wait_for_arm_status -> start_from_measured_pose -> make_station(hardware=True)
        -> add_controller -> DRILL_STATUS / DRILL_STOP -> run in real time

Start-up, as in the paper: the operator jogs the drill near the surface (the lab's
pendant, or ``craniodrill jog``) so the circle stays in the camera's view; the trial then
takes the current tip position as the circle's first point (phi = -pi): the centre lies
one radius along +x of F_R from the tip, every trajectory point starts at the tip's
height. The controller never sees ground truth, so the summary's outcome is the
controller's own judgement (``judged_by: controller``); the emulator writes the
ground-truth outcome on its side.

Every channel is logged as it arrives (``craniodrill.hardware.channel_log``: lcm-logger
on the lab's multicast URL, ``lcm_all.lcm``; CAMERA frames one in
``hardware.log_camera_every`` in ``camera.lcm``), and the controller's own signals to
``signals.lcm`` as ``simulate`` writes them.
"""

from __future__ import annotations

import dataclasses as dc
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from drake import lcmt_drake_signal, lcmt_iiwa_status
from pydrake.common.yaml import yaml_dump_typed
from pydrake.lcm import DrakeLcm, DrakeLcmInterface
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmPublisherSystem
from tqdm import tqdm

from craniodrill.diagrams.controller import TrialStart, add_controller
from craniodrill.diagrams.scenario import Scenario, ScenarioError
from craniodrill.diagrams.trial import SIGNAL_LOG, TrialDiagram, add_signal_logs
from craniodrill.diagrams.workcell import NUM_ARM_JOINTS, make_arm_plant, tip_pose
from craniodrill.hardware.channel_log import SCENARIO_FILE, ChannelLog
from craniodrill.hardware.command_stream import CommandStreamer
from craniodrill.hardware.drill_status import (
    DRILL_STATUS_CHANNEL,
    DRILL_STOP_CHANNEL,
    STATES,
    DrillStatusSender,
    DrillStopListener,
)
from craniodrill.hardware.lcm_camera import CAMERA_CHANNEL
from craniodrill.hardware.station import (
    ARM_COMMAND_CHANNEL,
    ARM_STATUS_CHANNEL,
    FORCE_SENSOR_CHANNEL,
    make_hardware_station,
)
from craniodrill.hardware.timing import (
    TimingProbe,
    collect_arrivals,
    frame_phase,
    loop_events,
    loop_timing,
    next_tick,
    wait_until,
)
from craniodrill.systems.supervisor import DONE, REASONS

__all__ = ["HardwareError", "HardwareRun", "run_hardware"]
TIMING_FILE = "timing.json"  # the loop's raw wall times (hardware.timing.loop_events)
LOGGED_CHANNELS = (ARM_STATUS_CHANNEL, ARM_COMMAND_CHANNEL, FORCE_SENSOR_CHANNEL, CAMERA_CHANNEL,
                   DRILL_STATUS_CHANNEL, DRILL_STOP_CHANNEL)


class HardwareError(RuntimeError):
    """The lab's side is not there or not right; the text names the channel."""


def wait_for_arm_status(
    lcm: DrakeLcmInterface, channel: str, timeout_s: float,
    pump: Callable[[], None] | None = None,
) -> lcmt_iiwa_status:
    """The first good ``lcmt_iiwa_status`` on ``channel`` within ``timeout_s``, or a
    ``HardwareError`` naming the channel. ``pump`` (tests) advances an in-process
    emulator between polls."""
    received: list[bytes] = []
    listening = [True]  # pydrake subscriptions cannot be cancelled: the handler goes quiet

    def on_status(data: bytes) -> None:
        if listening[0]:
            received.append(data)

    lcm.Subscribe(channel, on_status)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if pump is not None:
                pump()
            lcm.HandleSubscriptions(10)
            for data in received:
                message = lcmt_iiwa_status.decode(data)
                if message.num_joints != NUM_ARM_JOINTS:
                    raise HardwareError(
                        f"{channel}: status has {message.num_joints} joints, the arm has "
                        f"{NUM_ARM_JOINTS}"
                    )
                if np.all(np.isfinite(message.joint_position_measured)):
                    return message
            received.clear()
    finally:
        listening[0] = False
    raise HardwareError(
        f"{channel}: no arm status within {timeout_s:.1f} s on {lcm.get_lcm_url()} "
        "(is the robot driver or `craniodrill sim-driver` running, with the same URL?)"
    )


def start_from_measured_pose(
    scenario: Scenario, q_measured: np.ndarray
) -> tuple[Scenario, TrialStart]:
    """The scenario with ``planner.center`` set from the measured tip, and the start (see
    the module docstring)."""
    tip = tip_pose(make_arm_plant(), np.asarray(q_measured)).translation()
    radius = 0.5 * scenario.planner.diameter
    phi_start = -np.pi
    center = [float(tip[0] - radius * np.cos(phi_start)),
              float(tip[1] - radius * np.sin(phi_start))]
    planner = dc.replace(scenario.planner, center=center)
    start = TrialStart(q=np.asarray(q_measured, dtype=float), z_start=float(tip[2]),
                       phi_start=phi_start)
    return dc.replace(scenario, planner=planner), start


def check_hardware_scenario(scenario: Scenario) -> None:
    """What the lab cannot run, as a one-line ``ScenarioError``."""
    if scenario.perception.mode == "oracle":
        raise ScenarioError(
            "perception.mode: oracle reads the specimen's ground truth, which the lab does "
            "not have; use image or image_force"
        )


@dc.dataclass
class HardwareTrial:
    trial: TrialDiagram
    scenario: Scenario
    stop_listener: DrillStopListener
    log: ChannelLog | None
    timing: TimingProbe


def build_hardware_trial(
    scenario: Scenario, lcm: DrakeLcmInterface, q_measured: np.ndarray,
    dry_run: bool = False, out_dir: Path | None = None, capture=None,
    streamer: CommandStreamer | None = None, log_clock: Callable[[], float] = time.time,
) -> HardwareTrial:
    """The hardware diagram: station on ``lcm`` + the controller started from
    ``q_measured`` + DRILL_STATUS / DRILL_STOP (+ the all-channel log in ``out_dir``,
    stamped by ``log_clock``). ``streamer``: see ``make_hardware_station``."""
    check_hardware_scenario(scenario)
    scenario, start = start_from_measured_pose(scenario, q_measured)
    # Freshness of the lab's inputs is judged from their timestamps by the station's
    # input monitor; a resting arm's encoders may read the same value for seconds.
    scenario = dc.replace(scenario, supervisor=dc.replace(scenario.supervisor,
                                                          stale_after=np.inf))
    suffix = scenario.lcm.channel_suffix
    builder = DiagramBuilder()
    station = builder.AddSystem(make_hardware_station(
        scenario, lcm, q_initial=start.q, dry_run=dry_run, capture=capture,
        streamer=streamer))
    stop = builder.AddNamedSystem("drill_stop", DrillStopListener(lcm, DRILL_STOP_CHANNEL + suffix))
    sources = {
        name: station.GetOutputPort(name)
        for name in ("arm.position_measured", "arm.tool_pose", "force_sensor.force",
                     "camera.rgb_image", "camera.tool_pose")
    }
    for name in ("force_sensor.tool_pose", "force_sensor.sample_time"):
        sources[name] = station.GetOutputPort(name)
    sources["e_stop"] = stop.GetOutputPort("e_stop")
    sources["fault"] = station.GetOutputPort("station.fault")
    # In real time the controller waits for each frame anyway: the network runs in this
    # process, and the camera-to-command latency is measured on exactly that.
    in_process = dc.replace(scenario, perception=dc.replace(scenario.perception,
                                                            image_worker=False))
    controller = add_controller(builder, in_process, sources, start,
                                stage_offset_s=scenario.hardware.stage_offset_s)
    builder.Connect(controller.q_cmd, station.GetInputPort("arm.position_commanded"))
    sender = builder.AddNamedSystem("drill_status", DrillStatusSender(scenario.planner.n))
    builder.Connect(controller["supervisor"].GetOutputPort("status"), sender.GetInputPort("status"))
    builder.Connect(controller["fusion"].GetOutputPort("c"), sender.GetInputPort("c"))
    builder.Connect(station.GetOutputPort("station.skew"), sender.GetInputPort("skew"))
    publisher = builder.AddNamedSystem(
        "drill_status.publisher",
        LcmPublisherSystem.Make(DRILL_STATUS_CHANNEL + suffix, lcmt_drake_signal, lcm,
                                publish_period=1.0 / scenario.hardware.status_rate_hz),
    )
    builder.Connect(sender.get_output_port(0), publisher.get_input_port())
    image = controller["image_completion"]
    probe = builder.AddNamedSystem("timing_probe", TimingProbe(
        1.0 / scenario.hardware.command_rate_hz,
        lambda: len(getattr(image, "update_seconds", ())),
        (*controller.chain, ("arm.command_gate", 1.0 / scenario.hardware.command_rate_hz, 0.0,
                             "discrete")),
        command_times=streamer.publish_times if streamer is not None else None))
    builder.Connect(station.GetOutputPort("camera.frame_time"), probe.GetInputPort("frame_time"))
    log = signals = None
    if out_dir is not None:
        log = ChannelLog(lcm, out_dir, tuple(name + suffix for name in LOGGED_CHANNELS),
                         CAMERA_CHANNEL + suffix, scenario.hardware.log_camera_every,
                         clock=log_clock)
        # The controller's own signals, as `simulate` writes them (no ground truth here).
        signals = add_signal_logs(builder, scenario, station, controller,
                                  Path(out_dir) / SIGNAL_LOG,
                                  force=station.GetOutputPort("force_sensor.force"))
    diagram = builder.Build()
    diagram.set_name("craniodrill_hardware")
    return HardwareTrial(TrialDiagram(diagram, station, controller, None, start, signals),
                         scenario, stop, log, probe)


class HardwareRun:
    """Steps the hardware diagram: ``step_to(t)``; ``finished`` once the supervisor is
    done; ``summary()`` is the controller's judgement. ``log_clock`` stamps the
    all-channel log where this process writes it (memq): by default the wall clock in
    real time and the simulated clock when stepped."""

    def __init__(self, scenario: Scenario, lcm: DrakeLcmInterface, dry_run: bool = False,
                 out_dir: Path | None = None, realtime: bool = False,
                 pump: Callable[[], None] | None = None, capture=None,
                 log_clock: Callable[[], float] | None = None):
        check_hardware_scenario(scenario)  # before waiting on the lab
        suffix = scenario.lcm.channel_suffix
        first = wait_for_arm_status(lcm, ARM_STATUS_CHANNEL + suffix,
                                    scenario.hardware.startup_timeout_s, pump)
        self.q_start = np.array(first.joint_position_measured)
        self.dry_run = dry_run
        # In real time on a network URL the commands stream from their own thread.
        self.streamer = None
        if (realtime and lcm.get_lcm_url().startswith("udpm://")
                and scenario.hardware.command_stream == "process"):
            self.streamer = CommandStreamer(lcm.get_lcm_url(), ARM_COMMAND_CHANNEL + suffix,
                                            scenario.hardware.command_rate_hz, self.q_start)
        if log_clock is None and not realtime:
            # Stepped: the log is stamped on the simulated clock (from the wall clock at
            # start), so arrival stamps keep the controller's timeline (``replay``).
            epoch = float(int(time.time()))
            log_clock = lambda: epoch + self.root.get_time()  # noqa: E731
        self.hardware = build_hardware_trial(scenario, lcm, self.q_start, dry_run, out_dir,
                                             capture, self.streamer, log_clock or time.time)
        self.scenario = self.hardware.scenario
        diagram = self.hardware.trial.diagram
        self.simulator = Simulator(diagram)
        if realtime:
            self.simulator.set_target_realtime_rate(1.0)
        self.root = self.simulator.get_context()
        controller = self.hardware.trial.controller
        self._supervisor = controller["supervisor"]
        self._status_port = self._supervisor.GetOutputPort("status")
        self._station = self.hardware.trial.station
        self.skews: list[np.ndarray] = []
        self._started = time.perf_counter()
        self.simulator.Initialize()
        if self.streamer is not None:
            self.streamer.start()
        self.frame_lock_start: tuple[float, float, float] | None = None
        self.frame_lock = self._lock_to_frames(lcm) if realtime else {"frame_lock": "stepped"}

    def _lock_to_frames(self, lcm: DrakeLcmInterface) -> dict:
        """Starts the real-time clock so that the image updates fall ``frame_lead_s`` after
        a CAMERA frame's arrival (``hardware.frame_lock_s``); returns what it found."""
        hardware, camera = self.scenario.hardware, self.scenario.perception.camera
        if hardware.frame_lock_s <= 0 or hardware.camera_source != "lcm":
            return {"frame_lock": "off"}
        frame_period = 1.0 / hardware.camera_rate_hz
        frames_per_update = hardware.camera_rate_hz / camera.rate_hz
        if abs(frames_per_update - round(frames_per_update)) > 1e-6:
            return {"frame_lock": f"off: the image rate {camera.rate_hz} Hz does not divide "
                                  f"the camera's {hardware.camera_rate_hz} Hz"}
        channel = CAMERA_CHANNEL + self.scenario.lcm.channel_suffix
        arrivals = collect_arrivals(lcm, channel, hardware.frame_lock_s)
        if len(arrivals) < 3:
            return {"frame_lock": f"off: {len(arrivals)} frames on {channel} in "
                                  f"{hardware.frame_lock_s} s"}
        phase, spread = frame_phase(arrivals, frame_period)
        # The first image update (the next step's, at the current time) runs at this wall
        # time; every later one a whole number of frame periods after it.
        start = next_tick(time.perf_counter() + 1e-3, frame_period, phase + hardware.frame_lead_s)
        wait_until(start)
        self.simulator.ResetStatistics()
        self.frame_lock_start = (start, frame_period, hardware.frame_lead_s)
        return {"frame_lock": "on", "frame_lock_frames": len(arrivals),
                "frame_lock_arrival_spread_ms": spread * 1e3}

    def status(self) -> np.ndarray:
        return self._status_port.Eval(self._supervisor.GetMyContextFromRoot(self.root))

    def skew(self) -> np.ndarray:
        return self._station.GetOutputPort("station.skew").Eval(
            self._station.GetMyContextFromRoot(self.root))

    def step_to(self, t: float) -> None:
        self.simulator.AdvanceTo(t)
        self.skews.append(self.skew())
        if self.hardware.log is not None:
            self.hardware.log.flush()

    @property
    def finished(self) -> bool:
        return int(self.status()[0]) == DONE

    def close(self) -> None:
        if self.streamer is not None:
            self.streamer.stop()
        if self.hardware.trial.log is not None:
            self.hardware.trial.log.close()
        if self.hardware.log is not None:
            self.hardware.log.close()

    def summary(self) -> dict:
        status = self.status()
        reason = REASONS[int(status[1])]
        outcome = {"none": "timeout", "completed": "criterion_met", "e_stop": "stopped"}.get(
            reason, "protective_stop")
        wall = time.perf_counter() - self._started
        skews = np.array(self.skews) if self.skews else np.full((1, 2), np.nan)
        t = float(self.root.get_time())
        return {
            "outcome": outcome,
            "success": outcome == "criterion_met" and not self.dry_run,
            "judged_by": "controller (no ground truth on this side)",
            "stop_reason": reason,
            "state": STATES[int(status[0])],
            "progress_at_stop": float(status[2]),
            "drilling_time_s": float(status[3]) if np.isfinite(status[3]) else t,
            "wall_time_s": wall,
            "realtime_factor": t / wall if wall > 0 else float("inf"),
            "simulated_time_s": t,
            "specimen": self.scenario.specimen.kind,
            "perception_mode": self.scenario.perception.mode,
            "plane_fit": self.scenario.planner.plane_fit,
            "dry_run": self.dry_run,
            "circle_center_m": list(self.scenario.planner.center),
            "skew_force_s_median": _nan_median(skews[:, 0]),
            "skew_camera_s_median": _nan_median(skews[:, 1]),
            "skew_force_s_max_abs": _nan_max_abs(skews[:, 0]),
            "skew_camera_s_max_abs": _nan_max_abs(skews[:, 1]),
            **loop_timing(self.hardware.timing),
            **self.frame_lock,
            "command_stream": "process" if self.streamer is not None else "diagram",
            "command_stream_realtime_priority": (
                self.streamer.realtime_priority if self.streamer is not None else None),
        }


def _nan_median(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


def _nan_max_abs(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.max(np.abs(values))) if values.size else None


def run_hardware(scenario: Scenario, lcm_url: str | None = None, dry_run: bool = False,
                 out_dir: Path | None = None) -> dict:
    """``craniodrill hardware``: the trial in real time with a live status line until the
    supervisor is done (or ``simulation.max_time_s``, or Ctrl-C: a protective stop is
    the lab's DRILL_STOP; Ctrl-C here stops commanding, and the arm driver holds)."""
    lcm = DrakeLcm(lcm_url or scenario.lcm.url)
    if out_dir is not None:  # what `craniodrill replay` re-runs the log with
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / SCENARIO_FILE).write_text(yaml_dump_typed(scenario))
    run = HardwareRun(scenario, lcm, dry_run=dry_run, out_dir=out_dir, realtime=True)
    end = scenario.simulation.max_time_s
    try:
        with tqdm(total=end, unit="s", file=sys.stderr, disable=not scenario.simulation.progress,
                  bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}{postfix}]") as bar:
            while run.root.get_time() < end - 1e-9 and not run.finished:
                run.step_to(min(end, run.root.get_time() + 0.5))
                if run.finished:  # two more DRILL_STATUS periods, so everyone sees "done"
                    run.step_to(run.root.get_time() + 2.0 / scenario.hardware.status_rate_hz)
                status, skew = run.status(), run.skews[-1]
                bar.set_postfix_str(
                    f"{STATES[int(status[0])]} {REASONS[int(status[1])]}  "
                    f"c>=stop {status[2]:.0%}  skew force {skew[0] * 1e3:+.0f} ms "
                    f"camera {skew[1] * 1e3:+.0f} ms", refresh=False)
                bar.update(run.root.get_time() - bar.n)
    except KeyboardInterrupt:
        print("craniodrill hardware: interrupted; the last command stands (the driver "
              "holds it)", file=sys.stderr)
    finally:
        run.close()
    summary = run.summary()
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        events = loop_events(run.hardware.timing)
        if run.frame_lock_start is not None:  # wall time of t = 0, frame period, lead
            events["frame_lock_start"] = list(run.frame_lock_start)
        (out_dir / TIMING_FILE).write_text(json.dumps(events) + "\n")
    return summary
