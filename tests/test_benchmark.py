"""The benchmark's figures table: targets checked, model cards read, the markdown."""

from __future__ import annotations

import json

from craniodrill.diagrams.benchmark import TARGETS, figures_table, gather_figures
from craniodrill.diagrams.cli import main


def test_gather_figures_checks_each_target_and_skips_what_was_not_measured(tmp_path):
    results = {"realtime_factor_oracle_trial": 9.99, "ik_solve_ms_median_n1": 0.2,
               "oracle_trial_joints_within_limits": True, "parallel_speedup_2_workers": 1.81,
               "hw_camera_to_command_latency_ms_p95": 46.0}
    rows = {row["figure"]: row for row in gather_figures(results, tmp_path)}
    assert set(rows) == set(results)  # nothing else measured, no model cards in tmp_path
    assert rows["realtime_factor_oracle_trial"]["met"] is False  # >= 10
    assert rows["ik_solve_ms_median_n1"]["met"] is True  # <= 0.2, on the bound
    assert rows["oracle_trial_joints_within_limits"]["met"] is True
    assert rows["parallel_speedup_2_workers"]["met"] is True
    assert rows["hw_camera_to_command_latency_ms_p95"]["met"] is False
    assert all(row["source"] == "craniodrill benchmark (this run)" for row in rows.values())
    assert {key for key, *_ in TARGETS} >= set(results)


def test_gather_figures_reads_the_model_cards(tmp_path):
    (tmp_path / "force_lstm_egg.json").write_text(json.dumps(
        {"force_eval": {"acc_at_0": 64.2}, "reproduce": ["craniodrill train force --kind egg"]}))
    (tmp_path / "image_net_mouse.json").write_text(json.dumps(
        {"val_metrics": {"map": 78.5, "mape": {"original": 25.0}}, "reproduce": ["a", "b"]}))
    rows = {row["figure"]: row for row in gather_figures({}, tmp_path)}
    assert rows["force_lstm_egg_test_acc0_percent"]["value"] == 64.2
    assert rows["force_lstm_egg_test_acc0_percent"]["met"] is False
    assert "craniodrill train force --kind egg" in rows["force_lstm_egg_test_acc0_percent"][
        "source"]
    assert rows["image_net_mouse_val_map"]["met"] is True
    assert rows["image_net_mouse_val_mape_percent"]["met"] is False  # <= 24
    assert rows["image_net_mouse_val_mape_percent"]["source"].endswith("a && b")
    # Once `evaluate image` has written the test split's figures, those are the rows.
    (tmp_path / "image_net_mouse.json").write_text(json.dumps(
        {"val_metrics": {"map": 78.5, "mape": {"original": 25.0}},
         "image_eval": {"map": 77.9, "mape": {"original": 2.5}}, "reproduce": ["a"]}))
    rows = {row["figure"]: row for row in gather_figures({}, tmp_path)}
    assert "image_net_mouse_val_map" not in rows
    assert rows["image_net_mouse_test_map"]["value"] == 77.9
    assert rows["image_net_mouse_test_map"]["met"] is False
    assert rows["image_net_mouse_test_mape_percent"]["met"] is True
    assert rows["image_net_mouse_test_map"]["source"] == "image_net_mouse.json (test split): a"


def test_figures_table_has_a_row_a_figure_and_the_machine():
    figures = [{"figure": "x", "value": 0.123456, "target": ">= 1", "met": False, "issue": 3,
                "source": "here"},
               {"figure": "y", "value": True, "target": "true", "met": True, "issue": 3,
                "source": "there"}]
    table = figures_table(figures, {"cpu_count": 2})
    lines = table.splitlines()
    assert lines[2] == "| `x` | 0.123 | >= 1 | **no** | 3 | here |"
    assert lines[3] == "| `y` | true | true | yes | 3 | there |"
    assert lines[-1] == "Machine: cpu_count 2."


def test_benchmark_only_ik_writes_the_json_and_the_table(tmp_path):
    assert main(["benchmark", "--only", "ik", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "benchmark.json").read_text())
    measured = {row["figure"] for row in results["figures"]}
    assert {"ik_solve_ms_median_n1", "ik_solve_ms_median_n5"} <= measured
    table = (tmp_path / "benchmark.md").read_text()
    assert "`ik_solve_ms_median_n1`" in table and "Machine: cpu_count" in table
