"""The simulated station: holds home, tracks a joint step, tool pose at home."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from craniodrill.diagrams.scenario import load_scenario
from craniodrill.diagrams.station import home_posture, home_tip_position, make_station
from craniodrill.diagrams.workcell import arm_joint_limits, make_arm_plant, nominal_apex


@pytest.fixture(
    scope="module", params=[1 / 128, 0.004, 0.001], ids=["dt128hz", "dt4ms", "dt1ms"]
)
def station_and_scenario(request):
    scenario = load_scenario(overrides=[f"simulation.time_step={request.param}"])
    return make_station(scenario), scenario


def _simulate(station, command, seconds, context=None):
    context = context or station.CreateDefaultContext()
    station.GetInputPort("arm.position_commanded").FixValue(context, command)
    simulator = Simulator(station, context)
    simulator.AdvanceTo(context.get_time() + seconds)
    return simulator, context


def test_station_exports_the_design_ports(station_and_scenario):
    station, _ = station_and_scenario
    for name in ("arm.position_measured", "arm.velocity_estimated", "arm.tool_pose"):
        station.GetOutputPort(name)
    assert station.GetInputPort("arm.position_commanded").size() == 8


def test_station_holds_home(station_and_scenario):
    station, scenario = station_and_scenario
    q_home = home_posture(scenario)
    context = station.CreateDefaultContext()
    worst = 0.0
    station.GetInputPort("arm.position_commanded").FixValue(context, q_home)
    simulator = Simulator(station, context)
    for t in np.arange(0.1, 2.0 + 1e-9, 0.1):
        simulator.AdvanceTo(t)
        q = station.GetOutputPort("arm.position_measured").Eval(context)
        worst = max(worst, np.max(np.abs(q - q_home)))
    assert worst < 1e-5


def test_station_tracks_a_joint_step(station_and_scenario):
    station, scenario = station_and_scenario
    q_home = home_posture(scenario)
    step = q_home.copy()
    step[4] += 0.05  # j3
    step[1] += 0.005  # the stage, m
    simulator, context = _simulate(station, step, 0.05)
    q_early = station.GetOutputPort("arm.position_measured").Eval(context).copy()
    assert np.max(np.abs(q_early - step)) > 1e-4  # a real servo takes time ...
    simulator.AdvanceTo(1.0)
    q = station.GetOutputPort("arm.position_measured").Eval(context)
    np.testing.assert_allclose(q, step, atol=1e-5)  # ... and then gets there
    v = station.GetOutputPort("arm.velocity_estimated").Eval(context)
    np.testing.assert_allclose(v, 0, atol=1e-4)


def test_station_reaches_a_ramp_command_one_step_later(station_and_scenario):
    # What ik.command_lead_s cancels: SAP's implicit PD with the command's velocity fed
    # forward puts the arm, at each step, where the command was one step before.
    station, scenario = station_and_scenario
    h = scenario.simulation.time_step
    q_home = home_posture(scenario)
    rate = np.zeros(8)
    rate[[0, 1, 4]] = [0.02, 0.001, 0.05]  # rail rad/s, stage m/s, j3 rad/s
    builder = DiagramBuilder()
    station = builder.AddSystem(station)
    ramp = PiecewisePolynomial.FirstOrderHold([0.0, 10.0], np.column_stack([q_home,
                                              q_home + 10.0 * rate]))
    source = builder.AddSystem(TrajectorySource(ramp))
    builder.Connect(source.get_output_port(), station.GetInputPort("arm.position_commanded"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = station.GetMyContextFromRoot(simulator.get_mutable_context())
    moving = rate != 0
    worst_lag_error, worst_still = 0.0, 0.0
    for k in range(round(0.5 / h), round(1.0 / h)):  # after the start transient
        simulator.AdvanceTo(k * h)
        q = station.GetOutputPort("arm.position_measured").Eval(context)
        # The command's time that the arm is at, per moving joint.
        lag = k * h - (q[moving] - q_home[moving]) / rate[moving]
        worst_lag_error = max(worst_lag_error, np.max(np.abs(lag - h)))
        worst_still = max(worst_still, np.max(np.abs(q[~moving] - q_home[~moving])))
    assert worst_lag_error < 0.01 * h  # a lag of exactly one step, to 1 % of it
    assert worst_still < 1e-6


def test_home_puts_the_tip_above_the_centre_with_the_tool_vertical(station_and_scenario):
    station, scenario = station_and_scenario
    plant = make_arm_plant()
    q_home = home_posture(scenario)
    _, context = _simulate(station, q_home, 0.01)
    X_R_tip = station.GetOutputPort("arm.tool_pose").Eval(context)
    expected = nominal_apex(plant) + [0.0, 0.0, scenario.station.home_height]
    np.testing.assert_allclose(home_tip_position(plant, scenario), expected)
    np.testing.assert_allclose(X_R_tip.translation(), expected, atol=1e-6)
    # Vertical to the IK solver's tolerance (1e-5 rad = 0.0006 deg).
    np.testing.assert_allclose(X_R_tip.rotation().col(2), [0, 0, -1], atol=2e-5)
    limits = arm_joint_limits(plant)
    margin = np.minimum(q_home - limits.lower, limits.upper - q_home) / limits.span
    assert np.all(margin >= 0.10)


def test_station_alone_peer_of_the_benchmark_runs_faster_than_real_time():
    from craniodrill.diagrams.benchmark import benchmark_station_alone

    factor = benchmark_station_alone(load_scenario())
    assert np.isfinite(factor) and factor > 1.0
