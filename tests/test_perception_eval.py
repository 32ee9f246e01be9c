"""`evaluate perception` (the paper's Table II): the error arithmetic on a hand-made
case, and the command end to end on one short held-out trial."""

import json
import subprocess
import sys

import numpy as np

from craniodrill.diagrams.perception_eval import estimate_errors, markdown_table


def test_estimate_errors_upsamples_the_bar_and_keeps_the_chosen_samples():
    # m = 2 bar points up-sampled to n = 4: [a, (a + b) / 2, b, (b + a) / 2].
    c_image = np.array([[0.0, 1.0], [0.5, 0.5], [1.0, 1.0]])
    c_fused = np.array([[0.0, 0.5, 1.0, 0.5], [0.6, 0.6, 0.6, 0.6], [1.0, 1.0, 1.0, 1.0]])
    c_true = np.array([[0.1, 0.5, 0.9, 0.5], [0.7, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 0.0]])
    errors = estimate_errors(c_image, c_fused, c_true, np.array([True, True, False]))
    np.testing.assert_allclose(errors["image_only"],
                               [[10.0, 0.0, 10.0, 0.0], [20.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(errors["image_force"],
                               [[10.0, 0.0, 10.0, 0.0], [10.0, 10.0, 10.0, 10.0]])


def test_markdown_table_shows_missing_values_as_dashes():
    report = {"kind": "egg", "seeds": [9000],
              "image_only": {"mape": {"original": 12.345, "k3": None}, "fps": 140.2},
              "image_force": {"mape": {"original": 10.0, "k3": None}, "fps": None}}
    table = markdown_table(report)
    assert "| image only | 12.35 | - | 140 |" in table
    assert "| image + force | 10.00 | - | - |" in table
    assert "outcomes" not in table
    report["closed_loop_outcomes"] = {"success": 1, "under_drill": 3}
    assert markdown_table(report).endswith(
        "Closed-loop outcomes of these trials (fusion in the loop): success 1, under_drill 3\n")


def test_evaluate_perception_runs_a_held_out_trial(tmp_path):
    # The tip starts 10 um above the shell so that it cuts within the short trial.
    result = subprocess.run(
        [sys.executable, "-m", "craniodrill.diagrams.cli", "evaluate", "perception",
         "--kind", "egg", "--trials", "1", "--kernels", "0", "5", "--workers", "2",
         "--set", "simulation.max_time_s=20", "--set", "specimen.initial_gap=[1.0e-5, 1.0e-5]",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "perception_eval.json").read_text())
    assert set(report["image_only"]["mape"]) == {"original", "k5"}
    for name in ("image_only", "image_force"):
        for value in report[name]["mape"].values():
            assert value is not None and 0.0 <= value <= 100.0
        assert report[name]["fps"] > 0
    assert report["image_force"]["fps"] < report["image_only"]["fps"]
    assert [t["samples"] > 0 for t in report["trials"]] == [True, True]
    assert sum(report["closed_loop_outcomes"].values()) == 2
    assert (tmp_path / "original" / "egg_9000" / "signals.lcm").is_file()
    assert "| image + force |" in (tmp_path / "perception_eval.md").read_text()
