"""The controller: completion estimation -> planner -> spline -> IK -> supervisor.

``add_controller(builder, scenario, sources, start)`` adds every block to any
DiagramBuilder, each under its DESIGN.md name (``image_completion``, ``force_completion``
(``perception.mode: image_force`` only), ``fusion``, ``plane_fit``, ``z_planner``,
``spline``, ``ik``, ``supervisor``; ``breakthrough`` where
``planner.breakthrough_ratio`` resolves above 0: by default eggs in ``image_force``; and
``image_bar``, a ``fusion`` without force, where ``planner.damper_estimate: image`` with
the force fused in, by default eggs: then ``plane_fit`` and ``z_planner`` read its c
and the supervisor and ``breakthrough`` the fused one), and connects them by port name.
``sources`` maps the signals the controller reads to output ports of whatever
is outside it — the simulated or the hardware station and, in simulation, the world:

    arm.position_measured, arm.tool_pose, force_sensor.force      (always)
    specimen.completion_true                                     (perception.mode oracle)
    camera.rgb_image                                             (image modes)
    e_stop                                                       (optional; default 0)
    fault                                                        (optional: hardware)
    camera.tool_pose, force_sensor.tool_pose    (optional: the tip pose at each sample's
                                                 own timestamp; default arm.tool_pose)
    force_sensor.sample_time                    (optional: that force sample's stamp)

Any block can be replaced without editing this builder: ``replace={"image_completion":
MyEstimator(...)}`` uses your system instead, as long as it has the same port names.
The controller's command is ``Controller.q_cmd`` (the supervisor's gated ``q_cmd``);
connect it to the station's ``arm.position_commanded``.
"""

from __future__ import annotations

import dataclasses as dc
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from pydrake.systems.framework import DiagramBuilder, OutputPort, System
from pydrake.systems.primitives import ConstantVectorSource

from craniodrill.diagrams.scenario import (
    Scenario,
    ScenarioError,
    breakthrough_ratio_for,
    damper_reads_image,
    max_residual_for,
    touch_level_for,
)
from craniodrill.diagrams.workcell import make_arm_plant, nominal_apex, solve_retract_posture
from craniodrill.diagrams.world import camera_pose
from craniodrill.models import MODELS_DIR
from craniodrill.systems.breakthrough import Breakthrough, BreakthroughRule
from craniodrill.systems.fusion import Fusion, force_weights
from craniodrill.systems.ik import Ik
from craniodrill.systems.oracle_completion import OracleCompletion
from craniodrill.systems.plane_fit import PlaneFit
from craniodrill.systems.spline import Spline, circle_points_xy
from craniodrill.systems.supervisor import Supervisor
from craniodrill.systems.z_planner import ZPlanner

BLOCKS = (
    "image_completion", "force_completion", "fusion", "image_bar", "breakthrough", "plane_fit",
    "z_planner", "spline", "ik", "supervisor",
)


@dc.dataclass(frozen=True)
class TrialStart:
    """Where the trial starts, as the operator set it: the arm posture (8), the tip height
    every trajectory point starts at (m, F_R) and the tip's angle on the circle (rad)."""

    q: np.ndarray
    z_start: float
    phi_start: float = -np.pi


@dc.dataclass
class Controller:
    systems: dict[str, System]
    q_cmd: OutputPort
    # The periodic chain from a completion estimate to the command, in order: (block,
    # period s, offset s, update kind) of fusion, z_planner, spline and ik
    # (``add_controller``; ``craniodrill.hardware.timing.chain_tick``).
    chain: tuple[tuple[str, float, float, str], ...] = ()

    def __getitem__(self, name: str) -> System:
        return self.systems[name]


def _default_image_completion(scenario: Scenario, points_xy: np.ndarray) -> System:
    mode = scenario.perception.mode
    if mode == "oracle":
        return OracleCompletion(
            points_xy,
            scenario.planner.m,
            rate_hz=scenario.perception.camera.rate_hz,
            occlusion_radius=scenario.perception.occlusion_radius,
            exponent=scenario.perception.oracle_exponent,
        )
    return make_image_completion(scenario)


def _checkpoint_path(configured: str, name: str, scenario: Scenario) -> Path:
    """``configured``, or the shipped ``models/<name>_<kind>.pt`` for the specimen kind."""
    if configured:
        return Path(configured)
    return Path(MODELS_DIR) / f"{name}_{scenario.specimen.kind}.pt"


def image_weights_path(scenario: Scenario) -> Path:
    """The image network's checkpoint: ``perception.image_weights``, or the shipped
    ``models/image_net_<kind>.pt`` for the specimen kind."""
    return _checkpoint_path(scenario.perception.image_weights, "image_net", scenario)


def make_image_completion(scenario: Scenario, worker: bool | None = None) -> System:
    """The ``image_completion`` block with the trained network for the specimen kind; with
    ``worker`` (None: ``perception.image_worker``) its network also runs in a child
    process, overlapped with the simulation (``perception.frame_worker``)."""
    path = image_weights_path(scenario)
    if not path.is_file():
        raise ScenarioError(
            f"perception.image_weights: no checkpoint at {path} (train one with "
            f"`craniodrill train image --kind {scenario.specimen.kind}`)"
        )
    blur_kernel = scenario.perception.image_test_blur
    if blur_kernel < 0 or (blur_kernel and blur_kernel % 2 == 0):
        raise ScenarioError(
            f"perception.image_test_blur: a Gaussian kernel is 0 (off) or odd, got {blur_kernel}"
        )
    from craniodrill.perception.image_net import make_frame_predictor
    from craniodrill.perception.image_training import load_image_net
    from craniodrill.systems.image_completion import ImageCompletion, Pinhole

    try:
        model = load_image_net(path, fuse=True)
    except (ValueError, RuntimeError, KeyError) as error:
        raise ScenarioError(f"perception.image_weights: {path}: {error}") from error
    camera = scenario.perception.camera
    planner = scenario.planner
    pinhole = Pinhole(
        X_R_C=camera_pose(),
        focal_px=camera.width * camera.working_distance / camera.field_of_view_width,
        principal_point=((camera.width - 1) / 2.0, (camera.height - 1) / 2.0),
    )
    prefetch = None
    if scenario.perception.image_worker if worker is None else worker:
        from craniodrill.perception.frame_worker import FramePredictorProcess

        prefetch = FramePredictorProcess(path, (camera.width, camera.height),
                                         scenario.perception.image_threads)
    return ImageCompletion(
        make_frame_predictor(model, scenario.perception.image_threads), pinhole,
        (camera.width, camera.height),
        center=np.asarray(planner.center, dtype=float), diameter=planner.diameter,
        height=float(nominal_apex(make_arm_plant())[2]), n=planner.n, m=planner.m,
        rate_hz=camera.rate_hz, occlusion_radius=scenario.perception.image_occlusion_radius,
        smoothing_time_constant=scenario.perception.image_bar_time_constant,
        calibration=model.metadata.get("bar_calibration"),
        gain=scenario.perception.image_completion_gain,
        test_blur_kernel=scenario.perception.image_test_blur,
        prefetch=prefetch,
    )


def force_weights_path(scenario: Scenario) -> Path:
    """The force LSTM's checkpoint: ``perception.force_weights``, or the shipped
    ``models/force_lstm_<kind>.pt`` for the specimen kind."""
    return _checkpoint_path(scenario.perception.force_weights, "force_lstm", scenario)


def load_force_network(scenario: Scenario):
    """The trained force LSTM for the specimen kind, with its ``acc_fit`` checked."""
    path = force_weights_path(scenario)
    if not path.is_file():
        raise ScenarioError(
            f"perception.force_weights: no checkpoint at {path} (train one with "
            f"`craniodrill train force --kind {scenario.specimen.kind}`)"
        )
    from craniodrill.perception.force_lstm import load_force_lstm

    try:
        model = load_force_lstm(path)
    except ValueError as error:
        raise ScenarioError(f"perception.force_weights: {error}") from error
    fit = model.metadata.get("acc_fit")
    if not fit or not all(np.isfinite([fit.get("a", np.nan), fit.get("b", np.nan)])):
        raise ScenarioError(
            f"perception.force_weights: {path} has no acc_fit (run `craniodrill evaluate "
            f"force --kind {scenario.specimen.kind}`)"
        )
    return model


def make_force_completion(scenario: Scenario, model, offset_s: float = 0.0) -> System:
    """The ``force_completion`` block running ``model`` (a loaded force LSTM), its first
    update at ``offset_s``."""
    from craniodrill.perception.force_lstm import make_predictor
    from craniodrill.systems.force_completion import ForceCompletion

    config = model.config
    return ForceCompletion(
        make_predictor(model, threads=scenario.perception.force_threads),
        window=config.window, horizon=config.horizon, rate_hz=config.rate_hz,
        center=np.asarray(scenario.planner.center, dtype=float), n=scenario.planner.n,
        offset_s=offset_s,
    )


def make_fusion(scenario: Scenario, force_model=None, offset_s: float = 0.0) -> System:
    """``fusion``: image only, or image + force with w2 from the model's ``acc_fit``."""
    planner = scenario.planner
    if force_model is None:
        return Fusion(planner.n, planner.m, planner.rate_hz, offset_s=offset_s)
    config, fit = force_model.config, force_model.metadata["acc_fit"]
    # Measured by `evaluate force` (1.0, no blind range, for weights without it).
    blind_level = float(force_model.metadata.get("force_blind_level", 1.0))
    return Fusion(
        planner.n, planner.m, planner.rate_hz, offset_s=offset_s, force_window=config.horizon,
        force_weights_k=force_weights(config.horizon, config.rate_hz, fit["a"], fit["b"]),
        memory_s=scenario.perception.fusion_memory_s,
        blind_level=blind_level,
        force_ceiling=blind_level if scenario.perception.fusion_force_ceiling else np.inf,
    )


def make_breakthrough(scenario: Scenario, offset_s: float = 0.0) -> System:
    """``breakthrough`` with the scenario's thresholds (``planner.breakthrough_*``)."""
    planner = scenario.planner
    try:
        rule = BreakthroughRule(ratio=breakthrough_ratio_for(scenario),
                                min_descent=planner.breakthrough_min_descent,
                                min_completion=planner.breakthrough_min_completion,
                                period_s=planner.period_s,
                                fill_gap=planner.breakthrough_fill_gap)
    except ValueError as error:
        raise ScenarioError(str(error)) from None
    return Breakthrough(planner.n, np.asarray(planner.center, dtype=float), planner.rate_hz,
                        rule, offset_s=offset_s)


def add_controller(
    builder: DiagramBuilder,
    scenario: Scenario,
    sources: Mapping[str, OutputPort],
    start: TrialStart,
    replace: Mapping[str, System] | None = None,
    stage_offset_s: float = 0.0,
) -> Controller:
    """Adds the controller (see the module docstring) and returns its blocks by name.

    All periodic blocks tick together by default. In one step the discrete updates (fusion,
    z_planner, ik) read the state from before it, so a new completion estimate waits a
    planner period at fusion -> z_planner and at z_planner -> spline: an image update
    reaches the IK two periods later. ``stage_offset_s`` > 0 starts the stages that far
    apart (fusion at 1x, plane_fit and z_planner 2x, spline 3x, ik 4x), so the estimate
    reaches the command in the same period, and the force network half its period after
    the image updates; the hardware diagram uses it
    (``hardware.stage_offset_s``). In simulation each extra event time would cost a full
    pass of Drake's dispatch.
    """
    fastest_hz = max(scenario.planner.rate_hz, scenario.ik.rate_hz)
    if not 0.0 <= 4 * stage_offset_s < 1.0 / fastest_hz:
        raise ScenarioError(
            f"hardware.stage_offset_s: 4 stages of {stage_offset_s} s must fit in one "
            f"planner or IK period (1/{fastest_hz} s) and be >= 0"
        )
    replace = dict(replace or {})
    unknown = set(replace) - set(BLOCKS)
    if unknown:
        raise ValueError(f"replace: no controller block named {sorted(unknown)}; have {BLOCKS}")
    planner = scenario.planner
    center = np.asarray(planner.center, dtype=float)
    points_xy = circle_points_xy(center, planner.diameter, planner.n)
    kinematics = make_arm_plant()

    def block(name: str, make) -> System:
        system = replace[name] if name in replace else make()
        return builder.AddNamedSystem(name, system)

    image_completion = block(
        "image_completion", lambda: _default_image_completion(scenario, points_xy)
    )
    with_force = scenario.perception.mode == "image_force"
    force_model = None
    if with_force and not ("force_completion" in replace and "fusion" in replace):
        force_model = load_force_network(scenario)
    # Staged (hardware): the force network runs half its period away from the image
    # updates (both on multiples of 0.05 s otherwise), off the frame's path to the command.
    force_offset = (0.5 / force_model.config.rate_hz
                    if stage_offset_s > 0 and force_model is not None else 0.0)
    force_completion = (
        block("force_completion",
              lambda: make_force_completion(scenario, force_model, force_offset))
        if with_force else None
    )
    offset = {name: k * stage_offset_s for name, k in
              (("fusion", 1), ("plane_fit", 2), ("z_planner", 2), ("spline", 3), ("ik", 4))}
    fusion = block("fusion", lambda: make_fusion(scenario, force_model, offset["fusion"]))
    # planner.damper_estimate: image: the image's bar, as fusion gives it without force.
    image_bar = (block("image_bar", lambda: make_fusion(scenario, None, offset["fusion"]))
                 if damper_reads_image(scenario) else None)
    planning_c = (image_bar if image_bar is not None else fusion).GetOutputPort("c")
    plane_fit = block(
        "plane_fit",
        lambda: PlaneFit(
            center, planner.diameter, planner.n, planner.plane_fit_min_points,
            planner.plane_fit_min_arc, enabled=planner.plane_fit, rate_hz=planner.rate_hz,
            margin_sigmas=planner.plane_fit_margin_sigmas,
            sigma_floor=planner.plane_fit_sigma_floor,
            reach=planner.plane_fit_reach if planner.plane_fit_reach >= 0 else np.inf,
            max_residual=max_residual_for(scenario),
            fit_heights=planner.plane_fit_heights,
            touch_level=touch_level_for(scenario),
            offset_s=offset["plane_fit"],
        ),
    )
    breakthrough_ratio = breakthrough_ratio_for(scenario)
    breakthrough = (
        block("breakthrough", lambda: make_breakthrough(scenario, offset["z_planner"]))
        if breakthrough_ratio > 0 or "breakthrough" in replace else None
    )
    z_planner = block(
        "z_planner",
        lambda: ZPlanner(
            planner.n, planner.v_z, planner.rate_hz, start.z_start,
            max_slope=planner.max_neighbour_slope,
            spacing=np.pi * planner.diameter / planner.n,
            offset_s=offset["z_planner"],
            with_hold=breakthrough is not None,
        ),
    )
    spline = block(
        "spline",
        lambda: Spline(
            center, planner.diameter, planner.n, planner.period_s, planner.rate_hz,
            phi_start=start.phi_start, t_start=0.0, offset_s=offset["spline"],
        ),
    )
    ik = block("ik", lambda: Ik(kinematics, scenario.ik, start.q, offset_s=offset["ik"]))
    supervisor = block(
        "supervisor",
        lambda: Supervisor(
            scenario.supervisor, planner.n, planner.stop_fraction, planner.stop_level,
            start_height=start.z_start, q_initial=start.q,
            retract_posture=lambda q, distance: solve_retract_posture(kinematics, q, distance),
            ik_status_size=ik.GetOutputPort("ik_status").size(),
        ),
    )

    def connect(source: OutputPort, system: System, port: str) -> None:
        builder.Connect(source, system.GetInputPort(port))

    def external(name: str) -> OutputPort:
        if name not in sources:
            raise ValueError(f"add_controller: sources has no '{name}' (have {sorted(sources)})")
        return sources[name]

    for port_index in range(image_completion.num_input_ports()):
        name = image_completion.get_input_port(port_index).get_name()
        source = {
            "completion_true": "specimen.completion_true",
            # The tip where the frame was taken, where a station aligns by timestamp.
            "tip_pose": "camera.tool_pose" if "camera.tool_pose" in sources else "arm.tool_pose",
            "rgb_image": "camera.rgb_image",
        }.get(name, name)
        connect(external(source), image_completion, name)
    connect(image_completion.GetOutputPort("c_image"), fusion, "c_image")
    if force_completion is not None:
        connect(external("force_sensor.force"), force_completion, "force")
        connect(external("force_sensor.tool_pose" if "force_sensor.tool_pose" in sources
                         else "arm.tool_pose"), force_completion, "tip_pose")
        if "force_sensor.sample_time" in sources:  # the pose above is at that stamp
            connect(sources["force_sensor.sample_time"], force_completion, "sample_time")
        for port in ("c_force", "c_force_valid", "drill_index"):
            connect(force_completion.GetOutputPort(port), fusion, port)
    if image_bar is not None:
        connect(image_completion.GetOutputPort("c_image"), image_bar, "c_image")
    connect(planning_c, plane_fit, "c")
    connect(z_planner.GetOutputPort("z_points"), plane_fit, "z_points")
    connect(planning_c, z_planner, "c")
    connect(plane_fit.GetOutputPort("o_z"), z_planner, "o_z")
    if breakthrough is not None:
        connect(external("force_sensor.force"), breakthrough, "force")
        connect(external("force_sensor.tool_pose" if "force_sensor.tool_pose" in sources
                         else "arm.tool_pose"), breakthrough, "tip_pose")
        connect(z_planner.GetOutputPort("z_points"), breakthrough, "z_points")
        connect(fusion.GetOutputPort("c"), breakthrough, "c")
        connect(breakthrough.GetOutputPort("through"), z_planner, "hold")
    connect(z_planner.GetOutputPort("z_points"), spline, "z_points")
    connect(external("arm.position_measured"), ik, "q")
    connect(spline.GetOutputPort("tip_trajectory"), ik, "tip_trajectory")
    connect(supervisor.GetOutputPort("ik_enable"), ik, "enable")
    connect(fusion.GetOutputPort("c"), supervisor, "c")
    connect(ik.GetOutputPort("q_cmd"), supervisor, "q_cmd_ik")
    connect(external("arm.position_measured"), supervisor, "q")
    connect(external("arm.tool_pose"), supervisor, "tip_pose")
    connect(external("force_sensor.force"), supervisor, "force")
    connect(ik.GetOutputPort("ik_status"), supervisor, "ik_status")
    if "fault" in sources:  # the hardware station's input monitor
        connect(sources["fault"], supervisor, "fault")
    if "e_stop" in sources:
        connect(sources["e_stop"], supervisor, "e_stop")
    else:
        no_stop = builder.AddNamedSystem("e_stop", ConstantVectorSource([0.0]))
        connect(no_stop.get_output_port(), supervisor, "e_stop")

    systems = {
        "image_completion": image_completion,
        **({"force_completion": force_completion} if force_completion is not None else {}),
        "fusion": fusion,
        **({"image_bar": image_bar} if image_bar is not None else {}),
        **({"breakthrough": breakthrough} if breakthrough is not None else {}),
        "plane_fit": plane_fit,
        "z_planner": z_planner, "spline": spline, "ik": ik, "supervisor": supervisor,
    }
    periods = {"fusion": 1.0 / planner.rate_hz, "z_planner": 1.0 / planner.rate_hz,
               "spline": 1.0 / planner.rate_hz, "ik": 1.0 / scenario.ik.rate_hz}
    kinds = {"fusion": "discrete", "z_planner": "discrete", "spline": "unrestricted",
             "ik": "discrete"}
    chain = tuple((name, periods[name], offset[name], kinds[name]) for name in periods)
    return Controller(systems=systems, q_cmd=supervisor.GetOutputPort("q_cmd"), chain=chain)
