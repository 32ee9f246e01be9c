"""``craniodrill benchmark``: speed and accuracy figures, as JSON, with peers measured in
the same run (Drake's own DoDifferentialInverseKinematics for the IK).

Figures (keys of ``benchmark.json``):
- ``realtime_factor_oracle_trial``: simulated / wall time of a full oracle-mode egg trial
  on the default scenario (the whole diagram, logging included); ``oracle_trial_*``: its
  outcome, tip tracking of the servoed arm and largest tool-axis angle, from its log.
- ``ik_*`` / ``drake_diffik_*``: see ``craniodrill.diagrams.ik_benchmark``.
- ``machine``: what it ran on.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path

from craniodrill.diagrams.scenario import Scenario


def machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }


def benchmark_oracle_trial(scenario: Scenario) -> dict:
    from craniodrill.diagrams.metrics import trial_log_metrics
    from craniodrill.diagrams.trial import SIGNAL_LOG, run_trial

    scenario.simulation.progress = False
    with tempfile.TemporaryDirectory() as folder:
        summary = run_trial(scenario, out_dir=Path(folder))
        metrics = trial_log_metrics(Path(folder) / SIGNAL_LOG)
    return {
        "realtime_factor_oracle_trial": summary["realtime_factor"],
        **{f"oracle_trial_{key}": value for key, value in metrics.items()},
        "oracle_trial_outcome": summary["outcome"],
        "oracle_trial_simulated_s": summary["simulated_time_s"],
        "oracle_trial_wall_s": summary["wall_time_s"],
    }


def run_benchmark(scenario: Scenario, out_dir: Path, only: str | None = None) -> dict:
    from craniodrill.diagrams.ik_benchmark import benchmark_ik

    results: dict = {"machine": machine()}
    if only in (None, "trial"):
        results.update(benchmark_oracle_trial(scenario))
    if only in (None, "ik"):
        results.update(benchmark_ik())
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "benchmark.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
