"""ForceFeatureWindow, the ForceCompletion block stepped in a diagram, and the recorder."""

import json
from pathlib import Path

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from craniodrill.diagrams.force_dataset import record_force_dataset, trial_variation
from craniodrill.systems.force_completion import (
    ForceCompletion,
    ForceFeatureWindow,
    feature_row,
)


def test_feature_row_by_hand():
    row = feature_row([0.1, -0.2, -0.5], [0.011, 0.018, 0.1], 0.1 + 3e-7, 20.0,
                      np.array([0.01, 0.02]))
    np.testing.assert_allclose(row, [0.1, -0.2, -0.5, 0.001, -0.002, 0.1, -6e-6], atol=1e-15)
    first = feature_row([0, 0, 0], [0.0, 0.0, 0.2], None, 20.0, np.zeros(2))
    assert first[6] == 0.0 and first[5] == 0.2


def test_feature_window_ring_buffer():
    window = ForceFeatureWindow(window=2, rate_hz=20.0, center=(0.001, 0.0))
    assert not window.ready and window.rows().shape == (0, 7)
    window.push([1.0, 0.0, 0.0], [0.001, 0.004, 0.1000])
    assert not window.ready and window.rows().shape == (1, 7)
    window.push([2.0, 0.0, 0.0], [0.002, 0.004, 0.0999])
    assert window.ready
    rows = window.rows()
    np.testing.assert_allclose(rows[:, 0], [1.0, 2.0])
    np.testing.assert_allclose(rows[:, 3], [0.0, 0.001])
    np.testing.assert_allclose(rows[:, 6], [0.0, -1e-4 * 20.0])
    window.push([3.0, 0.0, 0.0], [0.003, 0.004, 0.0999])  # wraps: oldest dropped
    rows = window.rows()
    np.testing.assert_allclose(rows[:, 0], [2.0, 3.0])
    np.testing.assert_allclose(rows[:, 6], [-2e-3, 0.0], atol=1e-15)
    assert window.count == 3
    with pytest.raises(ValueError):
        ForceFeatureWindow(window=0)


class CountingPredict:
    """A stand-in network: records its windows, returns out-of-range values to clip."""

    def __init__(self, horizon: int):
        self.horizon = horizon
        self.windows: list[np.ndarray] = []

    def __call__(self, window: np.ndarray) -> np.ndarray:
        self.windows.append(window.copy())
        return np.linspace(-0.5, 1.5, self.horizon) + 0.0 * len(self.windows)


def stepped_block(window: int, horizon: int, predict):
    builder = DiagramBuilder()
    block = builder.AddNamedSystem(
        "force_completion",
        ForceCompletion(predict, window=window, horizon=horizon, rate_hz=20.0,
                        center=(0.0, 0.0)),
    )
    builder.ExportInput(block.GetInputPort("force"), "force")
    builder.ExportInput(block.GetInputPort("tip_pose"), "tip_pose")
    builder.ExportOutput(block.GetOutputPort("c_force"), "c_force")
    builder.ExportOutput(block.GetOutputPort("c_force_valid"), "c_force_valid")
    builder.ExportOutput(block.GetOutputPort("drill_index"), "drill_index")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.get_input_port(0).FixValue(context, np.array([0.01, -0.02, -0.3]))
    diagram.get_input_port(1).FixValue(context, RigidTransform([0.004, 0.0, 0.1]))
    return diagram, simulator, context


def test_force_completion_runs_at_20_hz_and_validates_after_a_window():
    window, horizon = 4, 3
    predict = CountingPredict(horizon)
    diagram, simulator, context = stepped_block(window, horizon, predict)
    c_force = diagram.GetOutputPort("c_force")
    valid = diagram.GetOutputPort("c_force_valid")
    simulator.AdvanceTo(0.12)  # ticks at 0, 0.05, 0.10: 3 rows
    assert valid.Eval(context)[0] == 0.0 and not predict.windows
    np.testing.assert_array_equal(c_force.Eval(context), np.zeros(horizon))
    simulator.AdvanceTo(0.17)  # tick 0.15: the 4th row fills the window
    assert valid.Eval(context)[0] == 1.0 and len(predict.windows) == 1
    np.testing.assert_allclose(c_force.Eval(context), [0.0, 0.5, 1.0])  # clipped
    # The tip at (4 mm, 0) about the centre: phi = 0, point n / 2 of the n = 320.
    assert diagram.GetOutputPort("drill_index").Eval(context)[0] == 160.0
    simulator.AdvanceTo(1.02)  # ticks 0.20 ... 1.00: 17 more
    assert len(predict.windows) == 18
    first = predict.windows[0]
    assert first.shape == (window, 7)
    np.testing.assert_allclose(first[:, :3], np.tile([0.01, -0.02, -0.3], (window, 1)))
    np.testing.assert_allclose(first[:, 3:6], np.tile([0.004, 0.0, 0.1], (window, 1)))
    np.testing.assert_array_equal(first[:, 6], 0.0)  # the tip does not move


def test_force_completion_with_a_real_network():
    import torch

    from craniodrill.perception.force_lstm import ForceLstm, ForceLstmConfig, make_predictor

    torch.manual_seed(0)
    model = ForceLstm(ForceLstmConfig(window=5, horizon=4, hidden=8, head_hidden=8)).eval()
    diagram, simulator, context = stepped_block(5, 4, make_predictor(model))
    simulator.AdvanceTo(0.32)
    values = diagram.GetOutputPort("c_force").Eval(context)
    assert diagram.GetOutputPort("c_force_valid").Eval(context)[0] == 1.0
    assert values.shape == (4,) and np.all((values > 0.0) & (values < 1.0))


def test_record_force_dataset_short_oracle_trial(tmp_path: Path):
    index = record_force_dataset("egg", 1, tmp_path, mode="oracle", max_time_s=20.0,
                                 workers=1, progress=False)
    on_disk = json.loads((tmp_path / "index.json").read_text())
    assert on_disk == json.loads(json.dumps(index))
    assert on_disk["rate_hz"] == 20.0 and len(on_disk["channels"]) == 8
    entry = on_disk["trials"][0]
    assert entry["split"] == "train" and entry["seed"] == 2000
    table = np.load(tmp_path / entry["file"])
    assert table.shape == (400, 8) and entry["rows"] == 400  # ticks 0 ... 19.95 s
    assert np.all(np.isfinite(table))
    completion = table[:, 7]
    assert np.all((completion >= 0.0) & (completion <= 1.0))
    # The tip goes round the 8 mm circle: x, y are relative to its centre.
    np.testing.assert_allclose(np.hypot(table[:, 3], table[:, 4]), 0.004, atol=2e-4)
    # v_z is the tick-to-tick height difference times 20 Hz.
    np.testing.assert_allclose(table[1:, 6], np.diff(table[:, 5]) * 20.0, atol=1e-12)
    assert table[0, 6] == 0.0
    # The force is the sensor's: noise on every axis.
    assert np.all(table[10:, :3].std(axis=0) > 0.0)

    # A longer recording into the same folder, same settings, keeps the trial it has.
    recorded_at = (tmp_path / entry["file"]).stat().st_mtime_ns
    longer = record_force_dataset("egg", 2, tmp_path, mode="oracle", max_time_s=20.0,
                                  workers=1, progress=False)
    assert [e["seed"] for e in longer["trials"]] == [2000, 2001]
    assert (tmp_path / entry["file"]).stat().st_mtime_ns == recorded_at
    assert longer["recorded_with"]["trials"] == 2 and longer["rows"] == 800


def test_interrupted_force_recording_keeps_its_index(tmp_path: Path, monkeypatch):
    from craniodrill.diagrams import force_dataset

    real_record = force_dataset.record_trial

    def record_then_interrupt(*job):
        if job[2] == 1:  # the second trial: the operator presses Ctrl-C
            raise KeyboardInterrupt
        return real_record(*job)

    monkeypatch.setattr(force_dataset, "record_trial", record_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        record_force_dataset("egg", 2, tmp_path, mode="oracle", max_time_s=2.0, workers=1,
                             progress=False)
    kept = json.loads((tmp_path / "index.json").read_text())
    assert [e["trial"] for e in kept["trials"]] == [0] and kept["complete"] is False
    recorded_at = (tmp_path / kept["trials"][0]["file"]).stat().st_mtime_ns

    monkeypatch.setattr(force_dataset, "record_trial", real_record)
    resumed = record_force_dataset("egg", 2, tmp_path, mode="oracle", max_time_s=2.0,
                                   workers=1, progress=False)
    assert [e["seed"] for e in resumed["trials"]] == [2000, 2001] and resumed["complete"]
    assert (tmp_path / kept["trials"][0]["file"]).stat().st_mtime_ns == recorded_at
    assert not (tmp_path / "index.json.tmp").exists()


def test_record_force_dataset_rejects_bad_arguments(tmp_path: Path):
    for kwargs, name in (({"kind": "cat"}, "kind"), ({"trials": 0}, "trials"),
                         ({"mode": "force"}, "mode"), ({"workers": 0}, "workers"),
                         ({"max_time_s": 0.0}, "max_time_s")):
        arguments = {"kind": "egg", "trials": 1, "out_dir": tmp_path, **kwargs}
        with pytest.raises(ValueError, match=name):
            record_force_dataset(**arguments)


def test_trial_variation_is_seeded_and_in_range():
    draws = [trial_variation(seed, (-9e-6, -3e-6), (0.6, 1.7)) for seed in range(200)]
    assert draws[7] == trial_variation(7, (-3e-6, -9e-6), (1.7, 0.6))  # order-free ranges
    v_z = np.array([d["planner.v_z"] for d in draws])
    exponent = np.array([d["perception.oracle_exponent"] for d in draws])
    assert np.all((v_z >= -9e-6) & (v_z <= -3e-6)) and np.all((exponent >= 0.6) & (exponent <= 1.7))
    # Spread over the ranges (uniform; log-uniform: as many below 1 as log(1/0.6)/log(1.7/0.6)).
    assert v_z.std() > 1e-6 and 0.35 < np.mean(exponent < 1.0) < 0.65
    assert trial_variation(7, None, (0.6, 1.7)).keys() == {"perception.oracle_exponent"}
    assert trial_variation(7, None, None) == {}


def test_varied_recording_stores_each_trials_draw_and_a_new_range_records_again(tmp_path: Path):
    index = record_force_dataset("egg", 1, tmp_path, mode="oracle", max_time_s=2.0, workers=1,
                                 progress=False, vary_v_z=(-9e-6, -3e-6),
                                 vary_exponent=(0.6, 1.7))
    entry = index["trials"][0]
    assert entry["variation"] == trial_variation(2000, (-9e-6, -3e-6), (0.6, 1.7))
    assert index["recorded_with"]["vary_v_z"] == [-9e-6, -3e-6]
    # Another range is another recording: the trial is recorded again, with its new draw.
    again = record_force_dataset("egg", 1, tmp_path, mode="oracle", max_time_s=2.0, workers=1,
                                 progress=False, vary_v_z=(-5e-6, -4e-6))
    assert again["trials"][0]["variation"] == trial_variation(2000, (-5e-6, -4e-6), None)
    for kwargs, message in (({"vary_v_z": (-9e-6, 3e-6)}, "vary-speed"),
                            ({"vary_exponent": (0.5, 2.0), "mode": "image"}, "--mode oracle"),
                            ({"vary_exponent": (0.0, 2.0), "mode": "oracle"}, "positive")):
        with pytest.raises(ValueError, match=message):
            record_force_dataset("egg", 1, tmp_path, **kwargs)
