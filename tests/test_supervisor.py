"""Supervisor: stop criterion, protective stops with reasons, retract, the q_cmd gate."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from craniodrill.systems.supervisor import (
    DONE,
    DRILLING,
    REASONS,
    RETRACTING,
    Supervisor,
    SupervisorConfig,
    completion_progress,
    retract_command,
    stop_criterion_met,
)

N = 20
Q0 = np.linspace(0.1, 0.8, 8)
RETRACT_OFFSET = np.full(8, 0.01)


def test_stop_criterion_is_fraction_of_points_at_level():
    c = np.array([0.9] * 8 + [0.5] * 2)
    assert stop_criterion_met(c, 0.8, 0.85)
    assert not stop_criterion_met(c, 0.81, 0.85)
    assert not stop_criterion_met(c, 0.8, 0.95)
    assert completion_progress(c, 0.85) == pytest.approx(0.8)


def test_retract_command_ramps_linearly_then_holds():
    a, b = np.zeros(2), np.array([1.0, -2.0])
    np.testing.assert_allclose(retract_command(a, b, 0.5, 2.0), [0.25, -0.5])
    np.testing.assert_allclose(retract_command(a, b, 5.0, 2.0), b)


def _supervisor(**config):
    system = Supervisor(
        SupervisorConfig(**config), N, stop_fraction=0.8, stop_level=0.85, start_height=0.1,
        q_initial=Q0, retract_posture=lambda q, distance: q + RETRACT_OFFSET * distance / 0.002,
    )
    context = system.CreateDefaultContext()
    inputs = {
        "c": np.zeros(N), "q_cmd_ik": Q0 + 0.001, "q": Q0, "force": np.array([0, 0, 0.2]),
        "e_stop": [0.0], "ik_status": [1.0],
    }
    for name, value in inputs.items():
        system.GetInputPort(name).FixValue(context, value)
    system.GetInputPort("tip_pose").FixValue(context, RigidTransform([0, 0, 0.0995]))
    return system, context, Simulator(system, context)


def _status(system, context):
    mode, reason, progress, stop_time = system.GetOutputPort("status").Eval(context)
    return int(mode), REASONS[int(reason)], progress, stop_time


def test_passes_the_ik_command_while_drilling():
    system, context, simulator = _supervisor()
    simulator.AdvanceTo(0.2)
    assert _status(system, context)[:2] == (DRILLING, "none")
    np.testing.assert_allclose(system.GetOutputPort("q_cmd").Eval(context), Q0 + 0.001)
    assert system.GetOutputPort("ik_enable").Eval(context)[0] == 1.0


def test_completion_retracts_then_holds():
    system, context, simulator = _supervisor()
    simulator.AdvanceTo(0.1)
    system.GetInputPort("c").FixValue(context, np.r_[np.full(16, 0.9), np.zeros(4)])
    simulator.AdvanceTo(0.2)
    mode, reason, progress, stop_time = _status(system, context)
    assert (mode, reason) == (RETRACTING, "completed") and progress == pytest.approx(0.8)
    assert 0.1 <= stop_time <= 0.2
    assert system.GetOutputPort("ik_enable").Eval(context)[0] == 0.0
    # Halfway through the 2 s retract (2 mm at 1 mm/s) the command is halfway there.
    simulator.AdvanceTo(stop_time + 1.0)
    q_stop = Q0 + 0.001
    np.testing.assert_allclose(
        system.GetOutputPort("q_cmd").Eval(context), q_stop + 0.5 * RETRACT_OFFSET, atol=1e-12
    )
    simulator.AdvanceTo(stop_time + 2.1)
    assert _status(system, context)[0] == DONE
    np.testing.assert_allclose(system.GetOutputPort("q_cmd").Eval(context), q_stop + RETRACT_OFFSET)


@pytest.mark.parametrize(
    ("port", "value", "reason"),
    [
        ("force", np.array([0.0, 0.5, -3.5]), "force_limit"),
        ("force", np.array([0.0, np.nan, 0.2]), "non_finite_input"),
        ("c", np.full(N, np.inf), "non_finite_input"),
        ("e_stop", [1.0], "e_stop"),
        ("tip_pose", RigidTransform([0, 0, 0.1 - 0.004]), "depth_floor"),
        ("ik_status", [0.0], "ik_failure"),
    ],
)
def test_protective_stops_name_their_reason(port, value, reason):
    system, context, simulator = _supervisor(stale_after=10.0)
    simulator.AdvanceTo(0.1)
    assert _status(system, context)[:2] == (DRILLING, "none")
    system.GetInputPort(port).FixValue(context, value)
    simulator.AdvanceTo(0.8)
    assert _status(system, context)[:2] == (RETRACTING, reason)


def test_a_frozen_force_sensor_is_stale():
    system, context, simulator = _supervisor(stale_after=0.5)
    simulator.AdvanceTo(0.4)
    assert _status(system, context)[1] == "none"
    simulator.AdvanceTo(0.7)  # the fixed force has not changed for > 0.5 s
    assert _status(system, context)[:2] == (RETRACTING, "stale_force")
