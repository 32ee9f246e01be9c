"""The controller's periodic chain and the hardware loop's timing: when a completion
estimate reaches the IK (exact ticks on hand-made cases, then a stepped diagram), and
the frame phase the real-time controller locks its clock to."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

from craniodrill.diagrams.controller import add_controller
from craniodrill.diagrams.scenario import ScenarioError, load_scenario
from craniodrill.diagrams.trial import trial_start
from craniodrill.diagrams.workcell import make_arm_plant, tip_pose
from craniodrill.diagrams.world import make_specimen_model
from craniodrill.hardware.timing import chain_tick, frame_phase, next_tick

PERIOD = 1.0 / 30.0


def test_next_tick_after_or_at():
    assert next_tick(0.1, PERIOD, 0.0) == pytest.approx(4 * PERIOD)  # 0.1 is tick 3
    assert next_tick(0.1, PERIOD, 0.0, at_t=True) == pytest.approx(0.1)
    assert next_tick(0.1, PERIOD, 0.001) == pytest.approx(0.101)
    assert next_tick(0.1, PERIOD, 0.001, at_t=True) == pytest.approx(0.101)
    assert next_tick(0.0995, PERIOD, 0.0) == pytest.approx(0.1)
    assert next_tick(-5.0, PERIOD, 0.002) == pytest.approx(0.002)  # k >= 0


KINDS = (("fusion", "discrete"), ("z_planner", "discrete"), ("spline", "unrestricted"),
         ("ik", "discrete"))


def test_chain_tick_waits_where_discrete_updates_meet():
    # All on one tick: the image's (unrestricted) update at 0.1 s is seen by fusion at
    # 0.1; z_planner sees fusion at 0.1333, the spline z_planner at 0.1667, and the IK
    # the (unrestricted) spline in the same step: two periods.
    chain = [(name, PERIOD, 0.0, kind) for name, kind in KINDS]
    assert chain_tick(0.1, chain) == pytest.approx(0.1 + 2 * PERIOD)
    # A discrete source waits one more period at fusion.
    assert chain_tick(0.1, chain, source_kind="discrete") == pytest.approx(0.2)
    staged = [(name, PERIOD, k * 1e-3, kind) for k, (name, kind) in enumerate(KINDS, start=1)]
    assert chain_tick(0.1, staged) == pytest.approx(0.104)
    # An update between ticks waits for the first stage's next tick.
    assert chain_tick(0.11, staged) == pytest.approx(0.1 + PERIOD + 0.004)


def test_frame_phase_wraps_around_the_period():
    rng = np.random.default_rng(3)
    k = np.arange(40)
    # Frames at 1 ms before and after a multiple of the period: the phase is ~0 (or ~T),
    # not the arithmetic mean of the residues (T / 2).
    arrivals = 100.0 + k * PERIOD + np.where(k % 2, 1e-3, -1e-3)
    phase, spread = frame_phase(arrivals, PERIOD)
    distance = min(phase, PERIOD - phase)
    assert distance < 1e-4
    assert spread == pytest.approx(1e-3, rel=0.05)
    jittered = 7.0 + 0.0123 + k * PERIOD + rng.normal(0.0, 5e-4, k.size)
    phase, spread = frame_phase(jittered, PERIOD)
    assert phase == pytest.approx((7.0123) % PERIOD, abs=3e-4)
    assert spread == pytest.approx(5e-4, rel=0.4)


class _StepEstimate(LeafSystem):
    """c_image: ``before``, then ``after`` from the periodic unrestricted update at ``at``
    on (the image block's kind of update, at its rate)."""

    def __init__(self, m: int, rate_hz: float, at: float, before: float, after: float):
        super().__init__()
        self._at, self._after = at, after
        self._state = self.DeclareDiscreteState(np.full(m, before))
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.DeclareStateOutputPort("c_image", self._state)

    def _update(self, context, state) -> None:
        if context.get_time() >= self._at - 1e-9:
            state.get_mutable_discrete_state(0).SetFromVector(
                np.full(self.get_output_port(0).size(), self._after))


def _ik_plans(stage_offset_s: float, step_at: float | None):
    """(time, the IK's planned segment end) at each IK tick over 0.35 s, the controller
    fed a c_image that jumps from 0.2 to 0.5 at ``step_at`` (None: never); and the
    controller's chain."""
    scenario = load_scenario(overrides=["simulation.progress=false"])
    start = trial_start(scenario, make_specimen_model(scenario))
    builder = DiagramBuilder()
    q = builder.AddSystem(ConstantVectorSource(start.q))
    pose = builder.AddSystem(ConstantValueSource(
        AbstractValue.Make(RigidTransform(tip_pose(make_arm_plant(), start.q)))))
    force = builder.AddSystem(ConstantVectorSource(np.zeros(3)))
    sources = {"arm.position_measured": q.get_output_port(),
               "arm.tool_pose": pose.get_output_port(),
               "force_sensor.force": force.get_output_port()}
    estimate = _StepEstimate(scenario.planner.m, scenario.perception.camera.rate_hz,
                             step_at if step_at is not None else np.inf, 0.2, 0.5)
    controller = add_controller(builder, scenario, sources, start,
                                replace={"image_completion": estimate},
                                stage_offset_s=stage_offset_s)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    ik = controller["ik"]
    plans = []
    _, period, offset, _ = controller.chain[-1]
    simulator.Initialize()
    for k in range(int(0.35 / period)):
        simulator.AdvanceTo(offset + k * period + 1e-6)
        ik_context = ik.GetMyContextFromRoot(context)
        plans.append((ik_context.get_time(), ik_context.get_discrete_state(0).value()[8:16].copy()))
    return plans, controller.chain


@pytest.mark.parametrize(("stage_offset_s", "reaches_ik_at"),
                         [(0.0, 0.1 + 2 * PERIOD), (0.001, 0.104)],
                         ids=["one_tick", "staged"])
def test_an_estimate_reaches_the_ik_through_the_chain(stage_offset_s, reaches_ik_at):
    # The estimate changes at the image update at 0.1 s: the IK's plan first differs from
    # the unchanged run at the tick chain_tick predicts from the controller's own chain.
    changed, chain = _ik_plans(stage_offset_s, step_at=0.1)
    unchanged, _ = _ik_plans(stage_offset_s, step_at=None)
    first = next(t for (t, a), (_, b) in zip(changed, unchanged, strict=True)
                 if not np.array_equal(a, b))
    assert first == pytest.approx(reaches_ik_at, abs=1e-5)
    assert first == pytest.approx(chain_tick(0.1, chain), abs=1e-5)


def test_stage_offsets_must_fit_in_one_period():
    scenario = load_scenario(overrides=["simulation.progress=false"])
    start = trial_start(scenario, make_specimen_model(scenario))
    with pytest.raises(ScenarioError, match="hardware.stage_offset_s"):
        add_controller(DiagramBuilder(), scenario, {}, start, stage_offset_s=0.01)
