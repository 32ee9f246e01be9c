"""``craniodrill ablation``: the four settings end to end (short trials), its figures on
hand-made trial summaries, and the same results from the process pool and a local dask
cluster."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
from scipy import stats

from craniodrill.diagrams.ablation import (
    SETTINGS,
    run_trials,
    setting_row,
    time_p_value,
)
from craniodrill.diagrams.cli import main

SHORT = ["simulation.max_time_s=4", "simulation.log_lcm=false"]


def _result(outcome: str, minutes: float, seed: int) -> dict:
    return {"outcome": outcome, "success": outcome == "success",
            "drilling_time_s": 60.0 * minutes, "seed": seed}


def test_a_settings_figures_on_hand_made_trials():
    results = [_result("success", 4.0, 0), _result("success", 5.0, 1),
               _result("over_drill_intervened", 3.0, 2), _result("under_drill", 6.0, 3)]
    row = setting_row(results)
    assert row["n"] == 4 and row["success_rate"] == 0.5
    assert row["over_drill_intervened_rate"] == 0.25 and row["under_drill_rate"] == 0.25
    assert row["over_drill_model_rate"] == 0.0 and row["timeout_rate"] == 0.0
    assert row["mean_time_min"] == pytest.approx(4.5)  # successes only
    assert row["mean_time_stopped_min"] is None  # these hand-made trials have no stop_reason
    assert row["times_min"] == [4.0, 5.0] and row["seeds"] == [0, 1, 2, 3]
    assert setting_row([_result("timeout", 9.0, 0)])["mean_time_min"] is None
    stopped = [dict(_result("success", 4.0, 0), stop_reason="completed"),
               dict(_result("under_drill", 2.0, 1), stop_reason="force_limit"),
               dict(_result("timeout", 9.0, 2), stop_reason="none")]
    assert setting_row(stopped)["mean_time_stopped_min"] == pytest.approx(3.0)


def test_time_p_value_is_welchs_and_needs_two_successes_a_side():
    fast, slow = [3.0, 3.2, 2.9, 3.1], [5.0, 5.5, 4.8, 5.2, 5.1]
    p = time_p_value(fast, slow)
    assert p == pytest.approx(stats.ttest_ind(fast, slow, equal_var=False).pvalue)
    assert p < 1e-4 and time_p_value(fast, fast) == pytest.approx(1.0)
    assert time_p_value([3.0], slow) is None and time_p_value(fast, []) is None


def test_a_two_trial_ablation_end_to_end(tmp_path, capsys):
    code = main(["ablation", "--kind", "egg", "--trials", "2", "--workers", "2",
                 *[item for override in SHORT for item in ("--set", override)],
                 "--out", str(tmp_path)])
    assert code == 0
    report = json.loads((tmp_path / "ablation.json").read_text())
    assert set(report["settings"]) == {"image_only", "image_force", "image_plane", "full"}
    for name, row in report["settings"].items():
        assert row["n"] == 2 and row["seeds"] == [0, 1]
        rates = [row[key] for key in ("success_rate", "under_drill_rate",
                                      "over_drill_model_rate", "over_drill_intervened_rate",
                                      "timeout_rate")]
        assert sum(rates) == pytest.approx(1.0 - row["errors"] / 2)
        for seed in (0, 1):  # each trial ran with its setting, in its own folder
            summary = json.loads((tmp_path / name / f"egg_{seed:03d}" / "summary.json")
                                 .read_text())
            mode = "image_force" if "force" in name or name == "full" else "image"
            assert summary["perception_mode"] == mode
            assert summary["plane_fit"] == (SETTINGS[name][1] == "planner.plane_fit=true")
    with open(tmp_path / "ablation.csv") as file:
        rows = list(csv.DictReader(file))
    assert [row["setting"] for row in rows] == list(SETTINGS)
    table = (tmp_path / "ablation.md").read_text()
    assert all(f"| {name} |" in table for name in SETTINGS) and "simulated" in table
    image = cv2.imread(str(tmp_path / "ablation.png"))
    assert image is not None and image.shape[0] > 200 and image.std() > 1.0
    assert json.loads(capsys.readouterr().out)["full"]["n"] == 2


def test_an_unknown_setting_is_named(capsys):
    assert main(["ablation", "--settings", "full", "fastest", "--out", "/tmp/x"]) == 2
    assert "fastest" in capsys.readouterr().err


def test_the_process_pool_and_a_dask_cluster_give_the_same_results(tmp_path):
    from distributed import LocalCluster

    overrides = ["perception.mode=oracle", "simulation.max_time_s=6",
                 "simulation.log_lcm=false"]
    tasks = [("egg", seed, overrides, None) for seed in (0, 3)]
    pooled = run_trials(tasks, workers=2)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        distributed = run_trials(tasks, executor=cluster.scheduler_address)
    keys = ("outcome", "seed", "tilt_deg", "drilling_time_s", "completion_mean",
            "cut_through_fraction", "max_membrane_depth_um")
    for a, b in zip(pooled, distributed, strict=True):
        assert {key: a[key] for key in keys} == {key: b[key] for key in keys}
    assert pooled[0]["seed"] == 0 and pooled[1]["seed"] == 3
    assert pooled[0]["tilt_deg"] != pooled[1]["tilt_deg"]  # two different specimens
    assert np.isfinite(pooled[0]["completion_mean"])


def test_resume_reads_the_trials_there_and_runs_only_the_new_ones(tmp_path, capsys):
    short = [item for override in SHORT for item in ("--set", override)]
    first = ["ablation", "--settings", "image_only", "full", "--workers", "1", *short,
             "--out", str(tmp_path)]
    assert main([*first, "--trials", "1"]) == 0
    done = tmp_path / "full" / "egg_000" / "summary.json"
    before = done.read_text()
    done.write_text(before.replace('"seed": 0', '"seed": 0, "kept": true'))  # marks the file
    assert main([*first, "--trials", "2", "--resume"]) == 0
    report = json.loads((tmp_path / "ablation.json").read_text())
    assert report["resumed_trials"] == 2  # seed 0 of both settings
    assert report["settings"]["full"]["seeds"] == [0, 1]
    assert '"kept": true' in done.read_text()  # read, not run again
    assert (tmp_path / "image_only" / "egg_001" / "summary.json").is_file()
    capsys.readouterr()
    assert main([*first, "--trials", "2", "--resume", "--set", "planner.plane_fit=false"]) == 1
    assert "run.json: --resume with other overrides" in capsys.readouterr().err


def test_pool_workers_run_one_blas_thread_unless_the_caller_chose(monkeypatch):
    import concurrent.futures
    import os

    from craniodrill.diagrams.ablation import _one_blas_thread

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    with _one_blas_thread(), concurrent.futures.ProcessPoolExecutor(
            1, max_tasks_per_child=1) as pool:
        seen = [pool.submit(os.getenv, name).result()
                for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")]
    assert seen == ["1", "3"]  # a spawned worker's environment
    assert "OPENBLAS_NUM_THREADS" not in os.environ  # and the caller's is as it was
