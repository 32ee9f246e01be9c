"""Stepped full-diagram trials in oracle mode: an egg and a mouse drilled through, and
faulted trials ending in a protective stop. Limits are asserted from the run's LCM log."""

import numpy as np
import pytest
from pydrake.systems.framework import LeafSystem

from craniodrill.diagrams.metrics import target_at_sample_times, trial_log_metrics
from craniodrill.diagrams.scenario import load_scenario
from craniodrill.diagrams.trial import SIGNAL_LOG, run_trial
from craniodrill.diagrams.workcell import arm_joint_limits, make_arm_plant
from craniodrill.hardware.log_reader import read_signal_log


def _assert_limits_held(log, scenario):
    limits = arm_joint_limits(make_arm_plant())
    for name in ("q", "q_cmd"):
        _, q = log[name]
        assert np.all(q >= limits.lower - 1e-9) and np.all(q <= limits.upper + 1e-9), name
    times, q_cmd = log["q_cmd"]
    speed = np.abs(np.diff(q_cmd, axis=0)) / np.diff(times)[:, None]
    assert np.all(speed <= limits.velocity * (1 + 1e-6))
    _, tip = log["tip"]
    assert np.degrees(tip[:, 3].max()) <= scenario.ik.theta_max_deg


def test_target_at_sample_times_moves_each_log_time_to_the_step_it_stands_for():
    # Log at 0, 0.3 and 1.0 s, plant step 0.25 s: the samples stand for 0, 0.5 and 1.0 s
    # (a step's state holds from the step before), the target interpolated there.
    times = np.array([0.0, 0.3, 1.0])
    target = np.array([[0.0, 1.0], [3.0, 1.0], [10.0, 2.0]])
    moved = target_at_sample_times(times, target, 0.25)
    np.testing.assert_allclose(moved, [[0.0, 1.0], [5.0, 1.0 + 0.2 / 0.7], [10.0, 2.0]])
    assert target_at_sample_times(times, target, None) is target


@pytest.mark.parametrize(
    "overrides",
    [[], ["specimen.kind=mouse", "specimen.seed=1"]],
    ids=["egg", "mouse"],
)
def test_oracle_trial_drills_through(tmp_path, overrides):
    scenario = load_scenario(overrides=["simulation.progress=false", "perception.mode=oracle",
                                        *overrides])
    summary = run_trial(scenario, out_dir=tmp_path)
    assert summary["stop_reason"] == "completed"
    assert summary["outcome"] == "success", summary
    assert summary["progress_at_stop"] >= scenario.planner.stop_fraction
    log = read_signal_log(tmp_path / SIGNAL_LOG)
    _assert_limits_held(log, scenario)
    metrics = trial_log_metrics(tmp_path / SIGNAL_LOG, scenario.simulation.time_step)
    assert metrics["tip_tracking_rms_um"] <= 5.0
    assert (tmp_path / "summary.json").is_file()


class _Fault(LeafSystem):
    """Passes a 3-vector through until ``at``, then a fault: a fixed value, or (value
    None) the last sample held forever (a frozen sensor)."""

    def __init__(self, at: float, value=None):
        super().__init__()
        self._at, self._value = at, value
        self._input = self.DeclareVectorInputPort("u", 3)
        self._held = self.DeclareDiscreteState(3)
        self.DeclarePeriodicDiscreteUpdateEvent(1 / 128, 0.0, self._sample)
        self.DeclareVectorOutputPort("y", 3, self._output)

    def _sample(self, context, state):
        if context.get_time() < self._at:
            state.get_mutable_vector().SetFromVector(self._input.Eval(context))

    def _output(self, context, output):
        if context.get_time() >= self._at and self._value is not None:
            output.SetFromVector(self._value)
        else:
            output.SetFromVector(context.get_discrete_state_vector().value())


@pytest.mark.parametrize(
    ("fault", "reason"),
    [(np.array([0.0, 0.0, -8.0]), "force_limit"), (None, "stale_force")],
    ids=["force_spike", "frozen_sensor"],
)
def test_faulted_trial_ends_in_a_protective_stop(tmp_path, fault, reason):
    scenario = load_scenario(overrides=["simulation.progress=false",
                                        "simulation.max_time_s=20"])

    def inject(builder, sources):
        fault_system = builder.AddNamedSystem("fault", _Fault(at=4.0, value=fault))
        builder.Connect(sources["force_sensor.force"], fault_system.get_input_port())
        return {**sources, "force_sensor.force": fault_system.get_output_port()}

    summary = run_trial(scenario, out_dir=tmp_path, tap=inject)
    assert summary["stop_reason"] == reason
    assert 4.0 <= summary["drilling_time_s"] <= 4.0 + scenario.supervisor.stale_after + 0.1
    log = read_signal_log(tmp_path / SIGNAL_LOG)
    times, tip = log["tip"]
    after = times > summary["drilling_time_s"] + 2.5  # retracted (2 mm at 1 mm/s) and held
    at_stop = np.argmin(np.abs(times - summary["drilling_time_s"]))
    np.testing.assert_allclose(tip[after, 2] - tip[at_stop, 2], 0.002, atol=1e-4)
    _assert_limits_held(log, scenario)
