"""perception.mode image_force: the controller adds force_completion and feeds fusion."""

from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator

from craniodrill.diagrams.controller import force_weights_path, load_force_network
from craniodrill.diagrams.scenario import ScenarioError, load_scenario
from craniodrill.diagrams.trial import build_trial
from craniodrill.hardware.log_reader import read_signal_log
from craniodrill.perception.force_lstm import (
    CHECKPOINT_FORMAT,
    ForceLstm,
    ForceLstmConfig,
    save_checkpoint,
)
from craniodrill.systems.fusion import force_weights


def untrained_checkpoint(path: Path, acc_fit: dict | None, **extra_metadata) -> Path:
    """A force LSTM checkpoint with the default sizes and untrained weights: enough to
    test the wiring (what it predicts does not matter here)."""
    torch.manual_seed(0)
    config = ForceLstmConfig()
    model = ForceLstm(config)
    model.set_normalisation(np.zeros(7), np.ones(7))
    metadata = {"format": CHECKPOINT_FORMAT, "config": asdict(config)}
    if acc_fit is not None:
        metadata["acc_fit"] = acc_fit
    metadata.update(extra_metadata)
    save_checkpoint(model, path, metadata)
    return path


def test_image_force_controller_wires_force_into_fusion(tmp_path: Path):
    weights = untrained_checkpoint(tmp_path / "force.pt", {"a": -8.0, "b": 80.0, "split": "val"},
                                   force_blind_level=0.7)
    scenario = load_scenario(overrides=[
        "perception.mode=image_force", f"perception.force_weights={weights}",
        "simulation.progress=false", "simulation.max_time_s=17",
    ])
    assert force_weights_path(scenario) == weights
    trial = build_trial(scenario, log_path=tmp_path / "signals.lcm")
    force_completion, fusion = trial.controller["force_completion"], trial.controller["fusion"]
    simulator = Simulator(trial.diagram)
    root = simulator.get_mutable_context()
    fusion_context = fusion.GetMyContextFromRoot(root)
    force_context = force_completion.GetMyContextFromRoot(root)
    simulator.AdvanceTo(15.0)  # less than one window (L = 320 ticks at 20 Hz = 16 s)
    assert fusion.GetInputPort("c_force_valid").Eval(fusion_context)[0] == 0.0
    simulator.AdvanceTo(16.5)
    assert fusion.GetInputPort("c_force_valid").Eval(fusion_context)[0] == 1.0
    c_force = force_completion.GetOutputPort("c_force").Eval(force_context)
    assert c_force.shape == (80,) and np.all((c_force >= 0) & (c_force <= 1))
    index = fusion.GetInputPort("drill_index").Eval(fusion_context)[0]
    assert 0 <= index < scenario.planner.n and index == int(index)
    # w2 from the checkpoint's acc_fit: output k weighted by acc(k / f) / 100.
    np.testing.assert_allclose(fusion._w2, force_weights(80, 20.0, -8.0, 80.0))
    assert fusion._blind_level == 0.7  # from the checkpoint's force_blind_level
    # The log carries what fusion was given, at 2 Hz from t = 0.
    trial.log.close()
    log = read_signal_log(tmp_path / "signals.lcm")
    samples = 34  # 0, 0.5, ..., 16.5 s
    assert log["c_image"][1].shape == (samples, scenario.planner.m)
    assert log["c_force"][1].shape == (samples, 80)
    np.testing.assert_array_equal(log["c_force"][1][-1], c_force)
    assert log["c_force_valid"][1][-1, 0] == 1.0 and log["c_force_valid"][1][0, 0] == 0.0
    assert log["drill_index"][1][-1, 0] == index
    # The breakthrough hold (on for fused eggs): wired from the sensor and the planner
    # into z_planner's hold, and logged; nothing is through 16.5 s in (no pass repeated).
    breakthrough, z_planner = trial.controller["breakthrough"], trial.controller["z_planner"]
    through = breakthrough.GetOutputPort("through").Eval(
        breakthrough.GetMyContextFromRoot(root))
    np.testing.assert_array_equal(
        z_planner.GetInputPort("hold").Eval(z_planner.GetMyContextFromRoot(root)), through)
    assert not through.any() and log["through"][1].shape == (samples, scenario.planner.n)


def test_the_damper_can_read_the_image_while_the_stop_reads_fusion(tmp_path: Path):
    """planner.damper_estimate=image: z_planner and plane_fit read the image's bar (an
    image-only fusion block), the supervisor and the hold the fused c."""
    weights = untrained_checkpoint(tmp_path / "force.pt", {"a": -8.0, "b": 80.0, "split": "val"},
                                   force_blind_level=0.7)
    scenario = load_scenario(overrides=[
        "perception.mode=image_force", f"perception.force_weights={weights}",
        "planner.damper_estimate=image", "simulation.progress=false",
        "simulation.max_time_s=17",
    ])
    trial = build_trial(scenario)
    systems = trial.controller.systems
    assert "image_bar" in systems and "breakthrough" in systems
    simulator = Simulator(trial.diagram)
    root = simulator.get_mutable_context()
    simulator.AdvanceTo(16.5)  # the force window is full: fusion now mixes in c_force

    def value(block: str, port: str) -> np.ndarray:
        system = systems[block]
        return system.GetInputPort(port).Eval(system.GetMyContextFromRoot(root))

    bar = systems["image_bar"].GetOutputPort("c").Eval(
        systems["image_bar"].GetMyContextFromRoot(root))
    fused = systems["fusion"].GetOutputPort("c").Eval(
        systems["fusion"].GetMyContextFromRoot(root))
    np.testing.assert_array_equal(value("z_planner", "c"), bar)
    np.testing.assert_array_equal(value("plane_fit", "c"), bar)
    np.testing.assert_array_equal(value("supervisor", "c"), fused)
    np.testing.assert_array_equal(value("breakthrough", "c"), fused)
    # The bar is fusion without force: both read the same image, and the force only adds.
    np.testing.assert_array_equal(value("image_bar", "c_image"), value("fusion", "c_image"))
    assert np.all(fused >= bar - 1e-12) and np.any(fused > bar)
    # Without the force there is one estimate: image mode has no bar.
    image_only = build_trial(load_scenario(overrides=[
        "perception.mode=image", "planner.damper_estimate=image",
        "simulation.progress=false"]))
    assert "image_bar" not in image_only.controller.systems


def test_the_breakthrough_hold_is_left_out_where_it_is_off():
    for overrides in (["perception.mode=image"], ["specimen.kind=mouse"],
                      ["planner.breakthrough_ratio=0"]):
        scenario = load_scenario(overrides=["simulation.progress=false", *overrides])
        trial = build_trial(scenario)
        assert "breakthrough" not in trial.controller.systems
        assert not trial.controller["z_planner"].HasInputPort("hold")
    # A ratio of 1 or more would flag every pass: a one-line error naming the key.
    with pytest.raises(ScenarioError, match="planner.breakthrough_ratio"):
        build_trial(load_scenario(overrides=["simulation.progress=false",
                                             "planner.breakthrough_ratio=1.5"]))


def test_image_force_needs_a_fitted_checkpoint(tmp_path: Path):
    missing = load_scenario(overrides=[
        "perception.mode=image_force", f"perception.force_weights={tmp_path / 'none.pt'}"])
    with pytest.raises(ScenarioError, match="perception.force_weights: no checkpoint"):
        load_force_network(missing)
    unfitted = untrained_checkpoint(tmp_path / "unfitted.pt", acc_fit=None)
    scenario = load_scenario(overrides=[
        "perception.mode=image_force", f"perception.force_weights={unfitted}"])
    with pytest.raises(ScenarioError, match="has no acc_fit"):
        load_force_network(scenario)
