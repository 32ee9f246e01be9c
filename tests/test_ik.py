"""Tests of the constrained MPC IK (systems/ik.py) and its benchmark (diagrams/ik_benchmark.py)."""

import dataclasses as dc
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.diagrams.ik_benchmark import benchmark_ik
from craniodrill.diagrams.workcell import (
    arm_joint_limits,
    make_arm_plant,
    nominal_apex,
    solve_tool_posture,
)
from craniodrill.systems.ik import (
    HOLD_BAD_MEASUREMENT,
    HOLD_DISABLED,
    STATUS_AXIS_ANGLE,
    STATUS_DEVIATION,
    STATUS_HOLD_REASON,
    STATUS_SOLVED,
    STATUS_TIP_ERROR,
    ArmKinematics,
    Ik,
    IkConfig,
    MpcIk,
    axis_angle,
    null_space_projector,
    perpendicular_basis,
)

DRILLING_AXIS = np.array([0.0, 0.0, -1.0])


class CircleTrajectory:
    """Stand-in for the spline's TipTrajectory: the 8 mm circle, one turn per 16 s."""

    def __init__(self, center, radius=0.004, period_s=16.0, phi_start=-math.pi):
        self.center = np.asarray(center, dtype=float)
        self.radius, self.rate, self.phi_start = radius, 2 * math.pi / period_s, phi_start

    def positions(self, times):
        phi = self.phi_start + self.rate * np.atleast_1d(np.asarray(times, dtype=float))
        ring = np.column_stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)])
        return self.center + self.radius * ring

    def velocities(self, times):
        phi = self.phi_start + self.rate * np.atleast_1d(np.asarray(times, dtype=float))
        return self.rate * self.radius * np.column_stack([-np.sin(phi), np.cos(phi), 0 * phi])


@dc.dataclass
class Limits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray


@pytest.fixture(scope="module")
def plant():
    return make_arm_plant()


@pytest.fixture(scope="module")
def kinematics(plant):
    return ArmKinematics(plant)


@pytest.fixture(scope="module")
def circle(plant):
    return CircleTrajectory(nominal_apex(plant) + [0.0, 0.0, 3.0e-4])


@pytest.fixture(scope="module")
def home(plant, circle):
    """The tool posture at the circle's start point, tool axis vertical."""
    return solve_tool_posture(plant, circle.positions([0.0])[0], joint_margin=0.15)


# -- plain math -------------------------------------------------------------------------


def test_perpendicular_basis_and_axis_angle():
    basis = perpendicular_basis(DRILLING_AXIS)
    np.testing.assert_allclose(basis @ basis.T, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(basis @ DRILLING_AXIS, 0.0, atol=1e-15)
    tilted = np.array([math.sin(0.01), 0.0, -math.cos(0.01)])
    assert axis_angle(tilted, DRILLING_AXIS) == pytest.approx(0.01, rel=1e-12)
    assert axis_angle(DRILLING_AXIS, DRILLING_AXIS) == 0.0
    assert axis_angle(-DRILLING_AXIS, DRILLING_AXIS) == pytest.approx(math.pi)


def test_null_space_projector_is_the_orthogonal_projector_onto_the_null_space():
    rng = np.random.default_rng(0)
    jacobian = rng.normal(size=(3, 8))
    projector = null_space_projector(jacobian)
    np.testing.assert_allclose(jacobian @ projector, 0.0, atol=1e-12)
    np.testing.assert_allclose(projector @ projector, projector, atol=1e-12)
    np.testing.assert_allclose(projector, projector.T, atol=1e-12)
    np.testing.assert_allclose(projector, np.eye(8) - np.linalg.pinv(jacobian) @ jacobian,
                               atol=1e-12)
    assert null_space_projector(np.zeros((3, 8))) is None


def test_kinematics_jacobians_match_finite_differences(kinematics, home):
    sample = kinematics.evaluate(home)
    step = 1e-7
    for joint in range(8):
        dq = np.zeros(8)
        dq[joint] = step
        moved = kinematics.evaluate(home + dq)
        np.testing.assert_allclose(
            (moved.tip_position - sample.tip_position) / step, sample.jacobian_tip[:, joint],
            atol=1e-6)
        np.testing.assert_allclose(
            (moved.axis - sample.axis) / step, sample.jacobian_axis[:, joint], atol=1e-6)
    assert axis_angle(sample.axis, DRILLING_AXIS) < 1e-4  # the tool posture is vertical


# -- the QP -----------------------------------------------------------------------------


def reference_plan(sample, targets, dq_previous, q_nominal, config, velocity_limits):
    """Independent dense least-squares solution of the unconstrained cost, in SI units
    with the documented weights (per um^2, urad^2, mrad^2)."""
    horizon, n = len(targets), 8
    basis = perpendicular_basis(config.drilling_axis)
    projector = np.eye(n) - np.linalg.pinv(sample.jacobian_tip) @ sample.jacobian_tip

    def select(k):  # delta_k = select(k) @ delta (k = 0 gives delta_0 = 0)
        matrix = np.zeros((n, n * horizon))
        if k >= 1:
            matrix[:, n * (k - 1) : n * k] = np.eye(n)
        return matrix

    rows, right = [], []

    def add(weight, matrix, vector):
        rows.append(math.sqrt(weight) * matrix)
        right.append(math.sqrt(weight) * vector)

    metric = np.diag(1.0 / velocity_limits)  # joint costs in units of the velocity limit
    for k in range(1, horizon + 1):
        increment = select(k) - select(k - 1)
        add(config.tracking_weight / 1e-12, sample.jacobian_tip @ select(k),
            targets[k - 1] - sample.tip_position)
        add(config.damping_weight / 1e-12, metric @ increment, np.zeros(n))
        if k == 1:
            add(config.smoothness_weight / 1e-12, metric @ increment, metric @ dq_previous)
        else:
            add(config.smoothness_weight / 1e-12,
                metric @ (increment - (select(k - 1) - select(k - 2))), np.zeros(n))
        add(config.posture_weight / 1e-6, projector @ select(k),
            -projector @ (sample.q - q_nominal))
        add(config.axis_centering_weight / 1e-6, basis @ sample.jacobian_axis @ select(k),
            -basis @ sample.axis)
    solution = np.linalg.lstsq(np.vstack(rows), np.concatenate(right), rcond=None)[0]
    return sample.q + solution.reshape(horizon, n)


@pytest.mark.parametrize("horizon", [1, 3])
def test_unconstrained_plan_matches_the_least_squares_solution(plant, kinematics, home, horizon):
    # Tight osqp tolerances: the weakly weighted null-space directions converge too.
    config = IkConfig(horizon=horizon, osqp_eps_abs=1e-9, osqp_eps_rel=1e-12,
                      osqp_max_iter=20000)
    mpc = MpcIk(arm_joint_limits(plant), config, home + 0.01)  # posture cost active
    sample = kinematics.evaluate(home)
    step = np.array([20e-6, -10e-6, 5e-6])  # a small straight step per period
    targets = sample.tip_position + np.outer(np.arange(1, horizon + 1), step)
    dq_previous = 1e-6 * np.arange(8)
    result = mpc.solve(sample, targets, dq_previous)
    assert result.solved and result.status == "solved"
    expected = reference_plan(sample, targets, dq_previous, home + 0.01, config,
                              arm_joint_limits(plant).velocity)
    np.testing.assert_allclose(result.q_plan, expected, atol=1e-10)
    np.testing.assert_allclose(result.increments[0], result.q_plan[0] - home, atol=1e-15)
    # Default tolerances: the tip (what tracking sees) agrees to 10 nm.
    default = MpcIk(arm_joint_limits(plant), IkConfig(horizon=horizon), home + 0.01)
    rough = default.solve(sample, targets, dq_previous)
    tips = (rough.q_plan - expected) @ sample.jacobian_tip.T
    assert np.max(np.abs(tips)) < 1e-8
    # The null space, where only the weak posture/damping costs act, converges loosely
    # at the default tolerances (tens of urad on a cold start; it moves no tip).
    assert np.max(np.abs(rough.q_plan - expected)) < 1e-4


def test_straight_step_moves_the_tip_onto_the_target(plant, kinematics, home):
    mpc = MpcIk(arm_joint_limits(plant), IkConfig(horizon=1), home)
    sample = kinematics.evaluate(home)
    target = sample.tip_position + np.array([30e-6, 0.0, 0.0])
    result = mpc.solve(sample, target[np.newaxis], np.zeros(8))
    moved = kinematics.evaluate(result.q_plan[0])
    assert np.linalg.norm(moved.tip_position - target) < 0.5e-6  # from 30 um
    assert np.linalg.norm(result.predicted_tips[0] - target) < 0.5e-6
    assert axis_angle(moved.axis, DRILLING_AXIS) < math.radians(0.01)


def check_plan(mpc, sample, result, dq_previous):
    """Every constraint of the plan, checked from its definition: joint positions
    exactly, the rest within the accepted solver tolerance."""
    tolerance = mpc.config.feasibility_tolerance
    q0 = sample.q
    plan = result.q_plan
    assert np.all(plan >= np.minimum(mpc.lower, q0))
    assert np.all(plan <= np.maximum(mpc.upper, q0))
    increments = np.diff(np.vstack([q0, plan]), axis=0)
    np.testing.assert_allclose(increments, result.increments, atol=1e-12)
    assert np.all(np.abs(increments) <= mpc.step_limit + tolerance)
    changes = np.diff(np.vstack([dq_previous, increments]), axis=0)
    assert np.all(np.abs(changes) <= mpc.acceleration_step_limit + tolerance)
    tilt_now = mpc.basis @ sample.axis
    tilts = tilt_now + (plan - q0) @ (mpc.basis @ sample.jacobian_axis).T  # linearised
    bound = np.maximum(mpc.polygon_offset, mpc.polygon_normals @ tilt_now)
    assert np.all(tilts @ mpc.polygon_normals.T <= bound + tolerance)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.filter_too_much])
@given(data=st.data())
def test_constraints_hold_for_random_postures_and_targets(plant, kinematics, home, data):
    """Random postures near home (axis kept near vertical), random targets from microns to
    an unreachable metre away, optionally tight limits that the targets push into."""
    horizon = data.draw(st.integers(1, 4), label="horizon")
    unit = st.floats(-1.0, 1.0)
    home_sample = kinematics.evaluate(home)
    tilt_jacobian = perpendicular_basis(DRILLING_AXIS) @ home_sample.jacobian_axis
    tilt_null = np.eye(8) - np.linalg.pinv(tilt_jacobian) @ tilt_jacobian
    direction = np.array(data.draw(st.lists(unit, min_size=8, max_size=8), label="posture"))
    q0 = home + 0.03 * tilt_null @ direction
    sample = kinematics.evaluate(q0)
    config = IkConfig(horizon=horizon)
    assume(axis_angle(sample.axis, DRILLING_AXIS) < 0.8 * math.radians(config.theta_max_deg))

    limits = arm_joint_limits(plant)
    if data.draw(st.booleans(), label="tight limits"):
        room_low = np.array(data.draw(st.lists(st.floats(2e-4, 0.02), min_size=8, max_size=8)))
        room_high = np.array(data.draw(st.lists(st.floats(2e-4, 0.02), min_size=8, max_size=8)))
        span = room_low + room_high
        # q0 sits inside the margin boundaries (the margin is a fraction of the span).
        limits = Limits(q0 - room_low - 0.03 * span, q0 + room_high + 0.03 * span,
                        limits.velocity)
    mpc = MpcIk(limits, config, home)

    scale = data.draw(st.sampled_from([1e-6, 1e-4, 3e-3, 0.05, 1.0]), label="distance")
    offset = scale * np.array(data.draw(st.lists(unit, min_size=3, max_size=3)))
    targets = sample.tip_position + np.outer(np.arange(1, horizon + 1) / horizon, offset)
    # The previous increment: realistic (what tracking at up to max_tip_speed gives) or
    # aggressive (half the acceleration limit on every joint, far beyond what this IK
    # commands); within the damper's own bound either way, so delta = 0 is feasible.
    aggressive = data.draw(st.booleans(), label="aggressive dq_previous")
    dq_previous = mpc.acceleration_step_limit * (0.5 if aggressive else 0.05) * np.array(
        data.draw(st.lists(unit, min_size=8, max_size=8), label="dq_previous"))
    dq_previous = np.clip(dq_previous, mpc.gain * np.minimum(mpc.lower - q0, 0) / 2,
                          mpc.gain * np.maximum(mpc.upper - q0, 0) / 2)

    result = mpc.solve(sample, targets, dq_previous)
    if not result.solved:
        # Allowed only from an aggressive state (osqp may not converge in max_iter): a
        # hold, no motion.
        assert aggressive, result.status
        assert result.status.startswith("hold:")
        np.testing.assert_array_equal(result.increments, 0.0)
        np.testing.assert_array_equal(result.q_plan, np.tile(q0, (horizon, 1)))
        return
    check_plan(mpc, sample, result, dq_previous)
    moved = kinematics.evaluate(result.q_plan[0])
    assert axis_angle(moved.axis, DRILLING_AXIS) <= math.radians(config.theta_max_deg)


def test_joints_approach_tight_limits_smoothly_and_never_cross(kinematics, home, plant):
    """A target far away drives the arm into artificial limits 5 mrad around home."""
    velocity = arm_joint_limits(plant).velocity
    limits = Limits(home - 0.005, home + 0.005, velocity)
    config = IkConfig(horizon=3)
    mpc = MpcIk(limits, config, home)
    q, dq = home.copy(), np.zeros(8)
    target = kinematics.evaluate(home).tip_position + np.array([0.05, 0.05, -0.05])
    closest = np.inf
    for _ in range(120):
        sample = kinematics.evaluate(q)
        result = mpc.solve(sample, np.tile(target, (3, 1)), dq)
        assert result.solved, result.status
        check_plan(mpc, sample, result, dq)
        q, dq = result.q_plan[0], result.increments[0]
        assert np.all(q >= mpc.lower) and np.all(q <= mpc.upper)  # exactly
        assert axis_angle(kinematics.evaluate(q).axis, DRILLING_AXIS) <= math.radians(1.0)
        closest = min(closest, float(np.min(np.minimum(q - mpc.lower, mpc.upper - q))))
    assert closest < 1e-4  # it did go up to a limit
    assert np.max(np.abs(dq)) < 1e-4  # and came to rest there


def test_infeasible_solve_holds_position(plant, kinematics, home):
    """At a margin boundary, moving towards it faster than the acceleration limit can
    stop in one period: no plan exists, so the command holds (dq = 0), no jump."""
    velocity = arm_joint_limits(plant).velocity
    mpc = MpcIk(Limits(home - 0.01, home + 0.01, velocity), IkConfig(horizon=2), home)
    q0 = home.copy()
    q0[2] = mpc.lower[2]  # j1 exactly at its margin boundary
    sample = kinematics.evaluate(q0)
    dq_previous = np.zeros(8)
    dq_previous[2] = -3.0 * mpc.acceleration_step_limit[2]
    targets = np.tile(sample.tip_position, (2, 1))
    solver = mpc.solver
    result = mpc.solve(sample, targets, dq_previous)
    assert not result.solved
    assert result.status.startswith("hold:") and "infeasible" in result.status
    np.testing.assert_array_equal(result.increments, 0.0)
    np.testing.assert_array_equal(result.q_plan, np.tile(q0, (2, 1)))
    # The same osqp object then solves the feasible problem.
    assert mpc.solve(sample, targets, np.zeros(8)).solved
    assert mpc.solver is solver and mpc.solver_setups == 1


def test_non_finite_or_singular_input_holds(plant, kinematics, home):
    mpc = MpcIk(arm_joint_limits(plant), IkConfig(horizon=2), home)
    sample = kinematics.evaluate(home)
    bad_targets = np.full((2, 3), np.nan)
    result = mpc.solve(sample, bad_targets, np.zeros(8))
    assert not result.solved and result.status == "hold: non-finite input"
    np.testing.assert_array_equal(result.increments, 0.0)
    singular = dc.replace(sample, jacobian_tip=np.zeros((3, 8)))
    result = mpc.solve(singular, np.tile(sample.tip_position, (2, 1)), np.zeros(8))
    assert not result.solved and "singular" in result.status
    nan_axis = dc.replace(sample, axis=np.array([np.nan, 0.0, -1.0]))
    assert not mpc.solve(nan_axis, np.tile(sample.tip_position, (2, 1)), np.zeros(8)).solved


def test_osqp_is_set_up_once_and_reused(plant, kinematics, home, circle):
    mpc = MpcIk(arm_joint_limits(plant), IkConfig(horizon=3), home)
    q, dq = home.copy(), np.zeros(8)
    solvers, interfaces = set(), set()
    for step in range(20):
        times = mpc.period * (step + np.arange(1, 4))
        result = mpc.solve(kinematics.evaluate(q), circle.positions(times), dq)
        assert result.solved
        solvers.add(id(mpc.solver))
        interfaces.add(id(mpc.solver.interface))
        q, dq = result.q_plan[0], result.increments[0]
    assert len(solvers) == 1 and len(interfaces) == 1 and mpc.solver_setups == 1


def test_kinematic_loop_tracks_the_circle(plant, kinematics, home, circle):
    config = IkConfig()
    mpc = MpcIk(arm_joint_limits(plant), config, home)
    h, horizon = mpc.period, mpc.horizon
    q, dq = home.copy(), np.zeros(8)
    errors, angles = [], []
    for step in range(200):  # 4 s, a quarter turn
        sample = kinematics.evaluate(q)
        errors.append(np.linalg.norm(sample.tip_position - circle.positions([step * h])[0]))
        angles.append(axis_angle(sample.axis, DRILLING_AXIS))
        result = mpc.solve(sample, circle.positions(h * (step + np.arange(1, horizon + 1))), dq)
        assert result.solved
        q, dq = result.q_plan[0], result.increments[0]
    assert math.sqrt(np.mean(np.square(errors))) < 0.1e-6
    assert max(angles) < math.radians(config.theta_max_deg)


# -- the LeafSystem ---------------------------------------------------------------------


def build_ik_diagram(plant, home, trajectory, *, feedback, config=None, enable=1.0,
                     measured=None):
    builder = DiagramBuilder()
    ik = builder.AddSystem(Ik(plant, config or IkConfig(), home))
    if feedback:
        builder.Connect(ik.GetOutputPort("q_cmd"), ik.GetInputPort("q"))
    builder.ExportInput(ik.GetInputPort("tip_trajectory"), "tip_trajectory")
    builder.ExportInput(ik.GetInputPort("enable"), "enable")
    if not feedback:
        builder.ExportInput(ik.GetInputPort("q"), "q")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("tip_trajectory").FixValue(context, AbstractValue.Make(trajectory))
    diagram.GetInputPort("enable").FixValue(context, [enable])
    if not feedback:
        diagram.GetInputPort("q").FixValue(context, home if measured is None else measured)
    return diagram, ik, simulator


def test_ik_system_ports_and_name(plant, home, circle):
    ik = Ik(plant, IkConfig(), home)
    assert ik.get_name() == "ik"
    assert ik.GetInputPort("q").size() == 8
    assert ik.GetInputPort("enable").size() == 1
    assert ik.GetOutputPort("q_cmd").size() == 8
    assert ik.GetOutputPort("ik_status").size() == 7
    assert not ik.HasDirectFeedthrough(ik.GetInputPort("q").get_index(),
                                       ik.GetOutputPort("q_cmd").get_index())


def test_ik_system_output_is_a_first_order_hold(plant, home, circle):
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=False)
    h = 1.0 / IkConfig().rate_hz
    simulator.AdvanceTo(2.5 * h)  # updates at 0, h, 2h done
    context = simulator.get_context()
    ik_context = ik.GetMyContextFromRoot(context)
    command = ik_context.get_discrete_state(0).get_value().copy()  # not a view
    start, end, t_start = command[:8], command[8:16], command[16]
    assert t_start == pytest.approx(2 * h)
    assert np.max(np.abs(end - start)) > 1e-6  # it is moving
    q_mid = ik.GetOutputPort("q_cmd").Eval(ik_context)
    np.testing.assert_allclose(q_mid, 0.5 * (start + end), atol=1e-14)
    # Continuous across the next update: the new segment starts where this one ends.
    simulator.AdvanceTo(3.0 * h + 1e-9)
    command = ik.GetMyContextFromRoot(simulator.get_context()).get_discrete_state(0).get_value()
    np.testing.assert_allclose(command[:8], end, atol=1e-15)
    status = ik.GetOutputPort("ik_status").Eval(ik.GetMyContextFromRoot(simulator.get_context()))
    assert status[STATUS_SOLVED] == 1.0


def test_ik_system_tracks_the_circle_in_a_kinematic_loop(plant, home, circle):
    config = IkConfig()
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=True, config=config)
    h = 1.0 / config.rate_hz
    errors, angles, previous = [], [], None
    step_limit = ik.mpc.step_limit
    for step in range(1, 151):  # 3 s
        simulator.AdvanceTo(step * h + 0.5 * h)
        ik_context = ik.GetMyContextFromRoot(simulator.get_context())
        status = ik.GetOutputPort("ik_status").Eval(ik_context)
        assert status[STATUS_SOLVED] == 1.0
        errors.append(status[STATUS_TIP_ERROR])
        angles.append(status[STATUS_AXIS_ANGLE])
        q_cmd = ik.GetOutputPort("q_cmd").Eval(ik_context).copy()
        if previous is not None:
            assert np.all(np.abs(q_cmd - previous) <= step_limit + 1e-9)
        previous = q_cmd
    assert math.sqrt(np.mean(np.square(errors))) < 1e-6  # m, RMS
    assert max(angles) < math.radians(config.theta_max_deg)
    assert ik.mpc.solver_setups == 1


def test_ik_system_command_leads_the_target_by_the_configured_latency(plant, home, circle):
    config = IkConfig(command_lead_s=0.003)
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=True, config=config)
    kinematics = ArmKinematics(plant)
    h = 1.0 / config.rate_hz
    for step in range(20, 40):
        t = step * h + 0.37 * h  # anywhere inside a period
        simulator.AdvanceTo(t)
        q_cmd = ik.GetOutputPort("q_cmd").Eval(ik.GetMyContextFromRoot(simulator.get_context()))
        tip = kinematics.evaluate(q_cmd).tip_position
        assert np.linalg.norm(tip - circle.positions([t + 0.003])[0]) < 0.2e-6
        assert np.linalg.norm(tip - circle.positions([t])[0]) > 4e-6  # 3 ms at 1.6 mm/s


def test_ik_system_disabled_holds_the_command(plant, home, circle):
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=True, enable=0.0)
    simulator.AdvanceTo(0.5)
    ik_context = ik.GetMyContextFromRoot(simulator.get_context())
    np.testing.assert_array_equal(ik.GetOutputPort("q_cmd").Eval(ik_context), home)
    status = ik.GetOutputPort("ik_status").Eval(ik_context)
    assert status[STATUS_SOLVED] == 0.0 and status[STATUS_HOLD_REASON] == HOLD_DISABLED


def test_ik_system_moves_a_deviated_command_towards_the_measurement_boundedly(
        plant, home, circle):
    measured = home.copy()
    measured[2] += 0.05  # j1 is 50 mrad away from the command (5x the tolerance)
    config = IkConfig()
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=False,
                                              config=config, measured=measured)
    h = 1.0 / config.rate_hz
    deviations = []
    for step in range(40):
        simulator.AdvanceTo(step * h + 1e-9)  # just after the update at step h
        ik_context = ik.GetMyContextFromRoot(simulator.get_context())
        command = ik_context.get_discrete_state(0).get_value().copy()
        start, end = command[:8], command[8:16]
        assert np.all(np.abs(end - start) <= ik.mpc.step_limit + 1e-9)  # never a jump
        status = ik.GetOutputPort("ik_status").Eval(ik_context)
        assert status[STATUS_SOLVED] == 1.0
        deviations.append(status[STATUS_DEVIATION])
    assert deviations[0] == pytest.approx(0.05)  # reported
    # Pulled in by at most half a period's acceleration allowance, down to the tolerance,
    # and then kept there although tracking would pull the command back.
    pull = 0.5 * ik.mpc.acceleration_step_limit[2]
    assert np.all(-np.diff(deviations) <= pull + 1e-6)
    assert max(deviations[-10:]) <= config.command_deviation_tolerance + 1e-6
    assert end[2] > home[2] + 0.03


def test_set_initial_command(plant, home, circle):
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=True)
    context = simulator.get_mutable_context()
    ik_context = ik.GetMyMutableContextFromRoot(context)
    other = home + 0.001
    ik.set_initial_command(ik_context, other)
    np.testing.assert_array_equal(ik.GetOutputPort("q_cmd").Eval(ik_context), other)


# -- the benchmark ----------------------------------------------------------------------


def test_benchmark_reports_every_key(plant):
    report = benchmark_ik(horizons=(1, 2), seconds=0.4, repeats=1)
    for suffix in ("n1", "n2"):
        for key in ("solve_ms_median", "solve_ms_p99", "tracking_rms_um",
                    "max_axis_angle_deg", "joints_within_limits"):
            assert f"ik_{key}_{suffix}" in report
        assert report[f"ik_tracking_rms_um_{suffix}"] < 5.0
        assert report[f"ik_max_axis_angle_deg_{suffix}"] < 1.0
        assert report[f"ik_joints_within_limits_{suffix}"] is True
        assert report[f"ik_to_drake_solve_ms_ratio_{suffix}"] > 0
    for key in ("solve_ms_median", "tracking_rms_um", "max_axis_angle_deg"):
        assert f"drake_diffik_{key}" in report
    assert report["drake_diffik_tracking_rms_um"] < 5.0


def test_ik_system_holds_on_a_non_finite_measurement(plant, home, circle):
    measured = home.copy()
    measured[3] = np.nan  # a corrupt arm message
    diagram, ik, simulator = build_ik_diagram(plant, home, circle, feedback=False,
                                              measured=measured)
    simulator.AdvanceTo(0.5)
    ik_context = ik.GetMyContextFromRoot(simulator.get_context())
    np.testing.assert_array_equal(ik.GetOutputPort("q_cmd").Eval(ik_context), home)
    status = ik.GetOutputPort("ik_status").Eval(ik_context)
    assert status[STATUS_SOLVED] == 0.0 and status[STATUS_HOLD_REASON] == HOLD_BAD_MEASUREMENT
    assert np.isnan(status[STATUS_DEVIATION])
