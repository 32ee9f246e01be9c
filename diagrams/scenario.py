"""The scenario: one typed YAML document that holds everything a run needs.

Loaded with ``pydrake.common.yaml.yaml_load_typed`` into the dataclasses below. The
dataclass defaults *are* the embedded default scenario (``craniodrill simulate`` with no
``--scenario`` runs it; ``default_scenario_yaml()`` prints it). A scenario file only
needs the keys it changes; ``--set key.path=value`` overrides single keys after the file.

User errors (a missing file, an unknown key, a wrong type, a value outside its choices)
raise ``ScenarioError`` whose message is one line naming the file and the key path.
"""


import contextlib
import dataclasses as dc
import difflib
import math
import types
import typing
from pathlib import Path
from typing import Any

import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from craniodrill.systems.camera import CameraConfig
from craniodrill.systems.force_sensor import ForceSensorConfig
from craniodrill.systems.ik import IkConfig
from craniodrill.systems.observer import ObserverConfig
from craniodrill.systems.specimen import SpecimenConfig
from craniodrill.systems.supervisor import SupervisorConfig


@dc.dataclass
class PerceptionConfig:
    # image_force (the full system: the image network fused with the force LSTM) | image
    # (the image network alone) | oracle (ground truth sampled like the camera: a fast
    # loop for tests of other blocks, and the drive of the image datasets).
    mode: str = "image_force"
    # The simulated microscope (its frame rate also paces the oracle's progress bar).
    camera: CameraConfig = dc.field(default_factory=CameraConfig)
    # Render camera frames in oracle mode too (datasets; costs ~7 ms a frame).
    camera_in_oracle: bool = False
    # Oracle mode, force datasets only: the oracle reports truth ** oracle_exponent (1:
    # the truth), so the feed at a given truth differs between trials
    # (systems/oracle_completion.py).
    oracle_exponent: float = 1.0
    # The image network's checkpoint ("": the shipped models/image_net_<kind>.pt).
    image_weights: str = ""
    # Torch threads of the network in the loop, set around each frame and restored after
    # (perception.torch_threads; 0: the process's, torch's default of one per core). One:
    # a second thread saves 0.3 ms of the 5.8 ms a frame in a trial alone, but beside the
    # LCM emulator on 2 cores the two threads wait on each other, and the camera-to-command
    # latency p95 was higher in six paired two-process runs out of six (2026-12-14: 64-156
    # ms with torch's default, 48-79 ms with one). Sweeps and dataset pools set 1 too.
    image_threads: int = 1
    # Simulation: run the image network in a child process, each frame handed over as soon
    # as the camera renders it and its answer taken at the next camera tick, where the
    # block would have run the network itself: the same predictions, computed on the
    # second core while this process goes on (perception/frame_worker.py). The hardware
    # controller and trials run side by side (sweep, ablation, datasets) leave it off.
    image_worker: bool = True
    # Image mode: bar points closer than this (xy) to the tip are taken as under the
    # drill, besides those the network marks as drill, m.
    image_occlusion_radius: float = 0.5e-3
    # Image mode: time constant of each bar point's low-pass filter of its readings,
    # before the bar's running maximum (0: none), s. A point is seen unchanged for most
    # of the 16 s turn, so a long one mostly averages the noise out of the maximum.
    image_bar_time_constant: float = 3.0
    # Image mode: factor on each calibrated bar reading (capped at 1). Above 1 it trades
    # an earlier stop for less pressing on points that are through but read below 1
    # (egg seeds 0-5 with plane fitting: 1.1 stopped all six early, 1.0 over-drilled one).
    image_completion_gain: float = 1.05
    # Image modes, evaluation only: blur each frame with a k x k Gaussian before the
    # network (the paper's robustness test, `evaluate perception`; 0: off), px.
    image_test_blur: int = 0
    # Points of the circle closer than this (xy) to the drill tip are hidden under the
    # drill in the camera's view, m.
    occlusion_radius: float = 0.002
    # image_force mode: the force LSTM's checkpoint ("": the shipped
    # models/force_lstm_<kind>.pt); fusion's weights come from its acc_fit metadata.
    force_weights: str = ""
    # Torch threads of the force LSTM in the loop (one is faster than two for its size).
    force_threads: int = 1
    # image_force: time constant of the force's per-point correction of the image,
    # carried between passes (systems/fusion.py); 0: the paper's rule, no memory. s
    fusion_memory_s: float = 0.0
    # image_force, paper's rule: read force predictions as at most the force network's
    # blind level (its metadata's force_blind_level; systems/fusion.py, Fusion); false:
    # as they are. Full system, seeds 0-19 (2026-12-15): mice 11/20 with it, 1/20
    # without (17 early stops); eggs 17/20, 16/20.
    fusion_force_ceiling: bool = True


@dc.dataclass
class PlannerConfig:
    plane_fit: bool = True  # online plane fitting (paper Sec. V-C)
    v_z: float = -6.0e-6  # nominal descent velocity, m/s (negative = down)
    diameter: float = 0.008  # circle diameter d, m
    n: int = 320  # trajectory points along the circle
    m: int = 32  # image progress-bar points along the circle
    rate_hz: float = 30.0  # planner update rate, Hz
    stop_fraction: float = 0.8  # stop when this fraction of points ...
    stop_level: float = 0.85  # ... reach this completion level
    period_s: float = 16.0  # one turn of the circle, s
    center: list[float] = dc.field(default_factory=lambda: [0.0, 0.0])  # (x0, y0) in F_R, m
    # Plane fitting needs touched points that span at least this arc (rad; mouse: pi,
    # KIND_DEFAULTS) ...
    plane_fit_min_arc: float = 1.0
    # ... and at least this many of them.
    plane_fit_min_points: int = 8
    # Untouched points move down to the plane plus this many standard deviations of its
    # prediction there (plane_fit.py rule 4) ...
    plane_fit_margin_sigmas: float = 2.0
    # ... the fit's residual spread counted at least this, m.
    plane_fit_sigma_floor: float = 5.0e-6
    # Heights the plane is fitted through: current (the touched points' present heights,
    # the paper's rule) or first_touch (their heights when first seen touched).
    plane_fit_heights: str = "current"
    # No plane when the touched points scatter about it by more than this (RMS), m ...
    # Negative: max_residual_for(planning_mode): 10 um for the oracle and the image's bar,
    # 25 um for the fused c, whose lift makes the touched points descend unevenly.
    plane_fit_max_residual: float = -1.0
    # ... and only untouched points this close (along the circle) to a touched one move
    # onto it, rad (a negative value: no limit).
    plane_fit_reach: float = -1.0
    # A point counts as touched once its completion exceeds this (plane_fit.py rule 1), 1.
    # Negative: the estimate's own floor, touch_level_for(mode): 0 (the paper's c != 0)
    # for the oracle's exact zeros, 0.05 for the image network, which reads about 0.014
    # on untouched shell.
    plane_fit_touch_level: float = -1.0
    # No point deeper than a neighbour by more than this slope (height over distance
    # along the circle; 0: no limit): the tip plunges at the slope times its speed along
    # the circle (systems/z_planner.py). The specimen's own slopes stay below about 0.2.
    max_neighbour_slope: float = 0.5
    # A point whose thrust per unit of planned descent falls below this fraction of its
    # own peak is through and is not lowered further (systems/breakthrough.py); 0: off.
    # Negative: breakthrough_ratio_for(mode, kind): 0.5 with the force fused in (egg),
    # off for the oracle, the image alone and mice (KIND_DEFAULTS).
    breakthrough_ratio: float = -1.0
    # ... counting only a descent since the previous pass of at least this, m ...
    breakthrough_min_descent: float = 4.0e-6
    # ... at points the estimate reads at least this cut, 1; and up to this many points
    # between two through points are held too (the burr there presses what they opened).
    breakthrough_min_completion: float = 0.7
    breakthrough_fill_gap: int = 3
    # Which estimate the damper and plane fitting read with the force fused in: fused
    # (the paper's c) or image (the image's own bar, up-sampled and never decreasing, as
    # in image + plane fitting); the fused c still drives the stop criterion and the
    # hold, and is what is logged. Eggs 19/20 and 20/20 with the membrane untouched and
    # a minute faster, against 19/20 and 20/20 with fused (README, The damper reads the
    # image). Mice: fused (KIND_DEFAULTS).
    damper_estimate: str = "image"


@dc.dataclass
class StationConfig:
    servo_bandwidth_hz: float = 15.0  # PD servo natural frequency per joint, Hz
    servo_damping_ratio: float = 1.0  # PD servo damping ratio
    # Home posture: the drill tip this high above the circle centre on the nominal
    # specimen apex, tool axis vertical, m.
    home_height: float = 0.002
    # Every joint of the home posture at least this fraction of its range from a limit.
    home_joint_margin: float = 0.15


@dc.dataclass
class SimulationConfig:
    max_time_s: float = 1200.0  # simulated time limit of a trial, s
    # MultibodyPlant discrete time step, s: the force sensor's 128 Hz sample period, so
    # that plant, specimen and sensor share one event grid (every extra event time costs
    # a full pass of Drake's dispatch). SAP's implicit PD is stable at any gain and its
    # arm reaches a command one step later (``ik.command_lead_s`` cancels that); 4 ms
    # costs 1.35x the wall time for the same tracking on the plant's own samples.
    time_step: float = 0.0078125
    progress: bool = True  # show a progress bar on stderr
    log_lcm: bool = True  # write the run's signals as an LCM log next to the summary


# LCM's default multicast group, kept on this host (ttl=0): the lab widens it on purpose.
HOST_LOCAL_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"


@dc.dataclass
class LcmConfig:
    url: str = HOST_LOCAL_LCM_URL  # LCM URL of the hardware diagram and the emulator
    channel_suffix: str = ""  # appended to every channel name


@dc.dataclass
class HardwareConfig:
    """The hardware diagram (``craniodrill hardware``) and its emulator (``sim-driver``)."""

    # lcm: frames arrive as lcmt_image_array on CAMERA (capture runs in its own process);
    # capture: OpenCV VideoCapture in this process on `capture_device`.
    camera_source: str = "lcm"
    # A device index ("0"), a video file, or a GStreamer pipeline (contains "!").
    capture_device: str = "0"
    camera_rate_hz: float = 30.0  # lab camera (and emulator) frame rate, Hz
    # How the emulator (and a capture process) packs CAMERA frames: jpeg | zlib | none.
    # Raw frames (0.9 MB at 640 x 480) overrun UDP receive buffers at 30 Hz.
    camera_compression: str = "jpeg"
    camera_jpeg_quality: int = 95
    arm_status_rate_hz: float = 200.0  # emulator's ARM8_STATUS rate (the lab's: >= 100), Hz
    command_rate_hz: float = 200.0  # ARM8_COMMAND rate, Hz
    status_rate_hz: float = 10.0  # DRILL_STATUS rate, Hz
    startup_timeout_s: float = 5.0  # wait this long for the first ARM8_STATUS, s
    startup_grace_s: float = 2.0  # inputs may be missing this long after the start, s
    monitor_rate_hz: float = 200.0  # input validation rate, Hz
    arm_stale_after_s: float = 0.1  # no new arm status this long -> protective stop, s
    force_stale_after_s: float = 0.1  # no new force sample this long -> protective stop, s
    camera_lost_after_s: float = 0.5  # no new frame this long -> protective stop, s
    # Velocity limit of the command gate, as a fraction of the model's joint limits: the
    # last check before ARM8_COMMAND (the IK plans within ik.velocity_scale of them).
    command_velocity_fraction: float = 0.8
    # How ARM8_COMMAND leaves in real time: from a process of its own at a steady rate
    # (process), or from the diagram's publish events (diagram; stepped runs always).
    command_stream: str = "process"
    # The controller's periodic chain fusion -> plane_fit, z_planner -> spline -> ik ticks
    # this far apart after the image update (``add_controller``), so a frame reaches the
    # command within one planner period, not one period per stage; 0: all on one tick,
    # as in simulation. s
    stage_offset_s: float = 0.001
    # Real time with camera_source lcm: before the first step, measure the CAMERA frames'
    # arrival phase over this long and start the controller's clock so that its image
    # updates fall frame_lead_s after an arrival (the frame is read as soon as it is in,
    # not up to a frame period later); 0: off. s
    frame_lock_s: float = 0.5
    # How long after a frame's arrival the image update runs: time for the station's
    # subscriber to take the frame in at a step before it. s
    frame_lead_s: float = 0.012
    log_camera_every: int = 30  # the all-channel log keeps one CAMERA frame in this many
    jog_step_m: float = 0.0001  # `craniodrill jog`: one key press moves the tip this far, m


@dc.dataclass
class Scenario:
    specimen: SpecimenConfig = dc.field(default_factory=SpecimenConfig)
    perception: PerceptionConfig = dc.field(default_factory=PerceptionConfig)
    planner: PlannerConfig = dc.field(default_factory=PlannerConfig)
    simulation: SimulationConfig = dc.field(default_factory=SimulationConfig)
    station: StationConfig = dc.field(default_factory=StationConfig)
    force: ForceSensorConfig = dc.field(default_factory=ForceSensorConfig)
    observer: ObserverConfig = dc.field(default_factory=ObserverConfig)
    ik: IkConfig = dc.field(default_factory=IkConfig)
    supervisor: SupervisorConfig = dc.field(default_factory=SupervisorConfig)
    lcm: LcmConfig = dc.field(default_factory=LcmConfig)
    hardware: HardwareConfig = dc.field(default_factory=HardwareConfig)


# plane_fit_touch_level < 0 resolves to the estimate's floor: the oracle reads exact
# zeros on untouched shell (0.05 there cost mouse seeds 4 and 5: points the burr had
# grazed, truth below 0.05, moved onto the plane into uncut bone and the force limit
# stopped the trial); the image network reads about 0.014 (0 left plane fitting inert).
TOUCH_LEVEL_BY_MODE: dict[str, float] = {"oracle": 0.0, "image": 0.05, "image_force": 0.05}


def damper_reads_image(scenario: Scenario) -> bool:
    """Whether the damper and plane fitting read the image's bar rather than the fused c
    (``planner.damper_estimate: image`` with the force fused in)."""
    return (scenario.perception.mode == "image_force"
            and scenario.planner.damper_estimate == "image")


def _or_mode_default(value: float, defaults: dict[str, float], mode: str) -> float:
    """``value``, or ``defaults[mode]`` when it is negative."""
    return value if value >= 0 else defaults[mode]


def planning_mode(scenario: Scenario) -> str:
    """The mode of the estimate the damper and plane fitting read: the perception mode,
    or ``image`` where they read the image's bar (``damper_reads_image``)."""
    return "image" if damper_reads_image(scenario) else scenario.perception.mode


def touch_level_for(scenario: Scenario) -> float:
    """``planner.plane_fit_touch_level``, or the mode's default when it is negative."""
    return _or_mode_default(scenario.planner.plane_fit_touch_level, TOUCH_LEVEL_BY_MODE,
                            planning_mode(scenario))


# plane_fit_max_residual < 0 resolves per mode of the estimate plane fitting reads
# (planning_mode: the image's where the damper reads the image's bar). 10 um guards
# tight mouse skulls, whose ring is not planar (plane_fit.py). With the force fused in,
# the LSTM lifts c for the 80 points ahead of the drill (fusion.py), so the touched
# points stop descending in chunks and scatter 14-18 um RMS about a plane even on an egg
# (3-4 um with the image alone, egg seed 1, 2026-12-13): at 10 um plane fitting declined
# all trial and the full system lost the plane's head start. 25 um: full-system eggs
# 11/20 against 9/20 (README).
MAX_RESIDUAL_BY_MODE: dict[str, float] = {"oracle": 10e-6, "image": 10e-6, "image_force": 25e-6}


def max_residual_for(scenario: Scenario) -> float:
    """``planner.plane_fit_max_residual`` (m), or the mode's default when it is negative."""
    return _or_mode_default(scenario.planner.plane_fit_max_residual, MAX_RESIDUAL_BY_MODE,
                            planning_mode(scenario))


# breakthrough_ratio < 0 resolves per mode: on (0.5) where the force is in the loop. On
# the egg full-system sweeps' logs it flags points through a pass or more before the image
# reads them cut (README, A breakthrough hold); the oracle reads the truth itself, and the
# image-only mode is the paper's setting without force. Mice: off (KIND_DEFAULTS).
BREAKTHROUGH_RATIO_BY_MODE: dict[str, float] = {"oracle": 0.0, "image": 0.0, "image_force": 0.5}


def breakthrough_ratio_for(scenario: Scenario) -> float:
    """``planner.breakthrough_ratio``, or the mode's default when it is negative; 0 is off."""
    return _or_mode_default(scenario.planner.breakthrough_ratio, BREAKTHROUGH_RATIO_BY_MODE,
                            scenario.perception.mode)


# Keys whose values come from a fixed set.
CHOICES: dict[str, tuple[str, ...]] = {
    "specimen.kind": ("egg", "mouse"),
    "perception.mode": ("image", "image_force", "oracle"),
    "planner.plane_fit_heights": ("current", "first_touch"),
    "planner.damper_estimate": ("fused", "image"),
    "hardware.camera_source": ("lcm", "capture"),
    "hardware.camera_compression": ("jpeg", "zlib", "none"),
    "hardware.command_stream": ("process", "diagram"),
}


# Number keys that must be positive (checked when the scenario is read, so a bad value is
# a one-line error naming the key, not a failure while the diagram is built).
POSITIVE: frozenset[str] = frozenset({"perception.oracle_exponent"})


# Defaults that depend on the specimen kind, by section: applied to every key a scenario
# does not set itself, so `--set specimen.kind=mouse` gives a plausible skull (DESIGN.md
# ranges) and the planner settings that suit it.
KIND_DEFAULTS: dict[str, dict[str, dict[str, Any]]] = {
    "egg": {},
    "mouse": {
        "specimen": {"thickness_mm": [0.15, 0.45], "curvature_radius_mm": 9.0, "tilt_deg": 3.0},
        # The ring of a curved mouse skull is not planar: a plane through a short touched
        # arc, even through the true surface, lies up to 0.5 mm below the rest of the ring
        # (README, Experiments), and untouched points moved onto it meet uncut bone at
        # depth (force-limit stops). Over half the ring the fit's residual shows whether
        # the ring is planar (plane_fit_max_residual), so the plane waits for that.
        # The mouse network reads points near cut-through high (bone thins without the
        # egg's clear membrane), so the criterion at 80 % of the ring fired with 38-81 %
        # of it through; at 95 % the full system succeeds on 14/20 and 15/20 mice (seeds
        # 0-19 / 20-39) against 7/20 and 9/20 at 80 %, the oracle on 20/20 (README, The
        # mouse network in bf16).
        # The breakthrough hold is off: the dura lies under sutures and bleeding bone,
        # where the thrust per unit of descent also falls at points far from through
        # (replayed on the mouse sweeps' logs: 260 of 1744 flags at true completion below 0.7,
        # eggs 10 of 2290).
        # The damper reads the fused c (the paper's rule): the LSTM's lifts of points
        # being cut slow their descent on thin bone; on the image's bar the full system
        # got 10/20 on seeds 0-19 against 14/20, with 4 observer stops (README, The
        # damper reads the image).
        "planner": {"plane_fit_min_arc": math.pi, "stop_fraction": 0.95,
                    "breakthrough_ratio": 0.0, "damper_estimate": "fused"},
    },
}


class ScenarioError(ValueError):
    """A user error in a scenario file or override; the message is one line."""


def default_scenario_yaml() -> str:
    """The embedded default scenario as YAML."""
    return yaml_dump_typed(Scenario())


def load_scenario(
    filename: str | Path | None = None, overrides: typing.Sequence[str] = ()
) -> Scenario:
    """Loads the default scenario, then ``filename`` (if any), then ``overrides``.

    Each override is ``key.path=value``; the value is read as YAML and converted to the
    key's type (``--set planner.v_z=-4e-6``, ``--set planner.plane_fit=false``).
    """
    source = str(filename) if filename is not None else "<default scenario>"
    data: dict[str, Any] = {}
    if filename is not None:
        path = Path(filename)
        if not path.is_file():
            raise ScenarioError(f"{source}: scenario file not found")
        try:
            loaded = yaml.safe_load(path.read_text())
        except yaml.YAMLError as error:
            mark = getattr(error, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            raise ScenarioError(f"{source}: not valid YAML{where}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ScenarioError(f"{source}: the top level must be a mapping of sections")
        data = loaded
        _check(Scenario, data, "", source)
    for override in overrides:
        _apply_override(data, override)
    kind = data.get("specimen", {}).get("kind", SpecimenConfig.kind)
    for section, defaults in KIND_DEFAULTS[kind].items():
        values = data.get(section, {})
        for key, value in defaults.items():
            values.setdefault(key, value)
        data[section] = values
    try:
        return yaml_load_typed(schema=Scenario, data=yaml.safe_dump(data), defaults=Scenario())
    except (RuntimeError, ValueError) as error:  # pragma: no cover - _check catches these
        raise ScenarioError(f"{source}: {str(error).splitlines()[0]}") from None


def _apply_override(data: dict[str, Any], override: str) -> None:
    where = f"--set {override}"
    key, sep, text = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"{where}: expected key.path=value")
    parts = key.split(".")
    schema: Any = Scenario
    node = data
    for depth, part in enumerate(parts):
        path = ".".join(parts[: depth + 1])
        fields = {f.name: f for f in dc.fields(schema)} if dc.is_dataclass(schema) else {}
        if part not in fields:
            raise ScenarioError(f"{where}: {_unknown_key_message(path, part, fields)}")
        field_type = _resolved_hints(schema)[part]
        if depth == len(parts) - 1:
            value = _parse_override_value(text, field_type, path, where)
            _check_value(field_type, value, path, where)
            node[part] = value
        else:
            if not dc.is_dataclass(field_type):
                raise ScenarioError(f"{where}: key '{path}' is not a section")
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ScenarioError(f"{where}: key '{path}' must be a mapping")
            node, schema = child, field_type


def _parse_override_value(text: str, field_type: Any, path: str, where: str) -> Any:
    if field_type is str:
        return text
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        raise ScenarioError(f"{where}: key '{path}': value is not valid YAML") from None
    # YAML 1.1 reads '1e-6' (no dot) as a string; accept it for float keys.
    if field_type is float and isinstance(value, str):
        with contextlib.suppress(ValueError):
            value = float(value)
    return value


def _resolved_hints(schema: type) -> dict[str, Any]:
    return typing.get_type_hints(schema)


def _unknown_key_message(path: str, name: str, fields: dict[str, Any]) -> str:
    close = difflib.get_close_matches(name, list(fields), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return f"unknown key '{path}'{hint}"


def _check(schema: type, data: dict[str, Any], prefix: str, source: str) -> None:
    fields = {f.name: f for f in dc.fields(schema)}
    hints = _resolved_hints(schema)
    for name, value in data.items():
        path = f"{prefix}{name}"
        if name not in fields:
            raise ScenarioError(f"{source}: {_unknown_key_message(path, str(name), fields)}")
        _check_value(hints[name], value, path, source)


def _type_name(field_type: Any) -> str:
    names = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}
    if field_type in names:
        return names[field_type]
    if typing.get_origin(field_type) is list:
        return f"a list of {_type_name(typing.get_args(field_type)[0])}"
    if dc.is_dataclass(field_type):
        return "a mapping"
    return str(field_type)


def _check_value(field_type: Any, value: Any, path: str, source: str) -> None:
    def fail(expected: str | None = None) -> typing.NoReturn:
        expected = expected or _type_name(field_type)
        raise ScenarioError(f"{source}: key '{path}' expects {expected}, got {value!r}")

    origin = typing.get_origin(field_type)
    if dc.is_dataclass(field_type):
        if not isinstance(value, dict):
            fail()
        _check(field_type, value, f"{path}.", source)
    elif origin is list:
        if not isinstance(value, list):
            fail()
        (item_type,) = typing.get_args(field_type)
        for index, item in enumerate(value):
            _check_value(item_type, item, f"{path}[{index}]", source)
    elif origin in (typing.Union, types.UnionType):
        options = typing.get_args(field_type)
        if value is None and type(None) in options:
            return
        (inner,) = [option for option in options if option is not type(None)]
        _check_value(inner, value, path, source)
    elif field_type is bool:
        if not isinstance(value, bool):
            fail()
    elif field_type is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
    elif field_type is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        if path in POSITIVE and not value > 0:
            fail("a positive number")
    elif field_type is str:
        if not isinstance(value, str):
            fail()
        choices = CHOICES.get(path)
        if choices is not None and value not in choices:
            fail("one of " + ", ".join(choices))
    else:  # pragma: no cover - a schema the checker does not know is a bug
        raise TypeError(f"scenario checker cannot check {field_type} at {path}")
