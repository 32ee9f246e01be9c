"""Seeded sweeps: N specimens of one kind, each trial a separate process.

Each seed draws its own specimen within DESIGN.md's ranges (``seeded_overrides``): eggs
tilted 0-15 deg with cap radius 20-30 mm and shells within 0.28-0.40 mm; mice tilted
0-10 deg with skull radius 6-12 mm and bone within 0.15-0.45 mm. The same seed gives the
same specimen and the same result on any machine and with any number of workers.
"""

from __future__ import annotations

import concurrent.futures
import json
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

OUTCOMES = ("success", "under_drill", "over_drill_model", "over_drill_intervened", "timeout")


# What a trial run beside others sets (prepended: a caller's own overrides still win):
# one torch thread, and no worker process for the image network, since the cores are
# taken.
SIDE_BY_SIDE_OVERRIDES = ("perception.image_threads=1", "perception.image_worker=false")


def seeded_overrides(kind: str, seed: int) -> list[str]:
    """Scenario overrides that make specimen ``seed`` of ``kind``."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7919]))
    if kind == "egg":
        tilt = rng.uniform(0.0, 15.0)
        radius = rng.uniform(20.0, 30.0)
        low = rng.uniform(0.28, 0.33)
        high = min(0.40, low + rng.uniform(0.03, 0.07))
    elif kind == "mouse":
        # Mice are clamped nearly level in a head holder; on the tightest skulls (6 mm)
        # a tilt would leave the 8 mm circle off the cap (slope over 60 deg), so the
        # largest tilt shrinks there.
        tilt_fraction = rng.uniform(0.0, 1.0)
        radius = rng.uniform(6.0, 12.0)
        tilt = 6.0 * tilt_fraction * min(1.0, (radius - 6.0) / 1.5)
        low = rng.uniform(0.15, 0.25)
        high = rng.uniform(0.30, 0.45)
    else:
        raise ValueError(f"kind must be egg or mouse, got {kind!r}")
    return [
        f"specimen.kind={kind}",
        f"specimen.seed={seed}",
        f"specimen.tilt_deg={tilt:.3f}",
        f"specimen.curvature_radius_mm={radius:.3f}",
        f"specimen.thickness_mm=[{low:.4f}, {high:.4f}]",
    ]


def run_one(kind: str, seed: int, overrides: Sequence[str], out_dir: str | None) -> dict:
    """One seeded trial (a picklable entry point for process pools and dask)."""
    from craniodrill.diagrams.scenario import load_scenario
    from craniodrill.diagrams.trial import run_trial

    scenario = load_scenario(
        overrides=[*seeded_overrides(kind, seed), *overrides, "simulation.progress=false"]
    )
    trial_dir = Path(out_dir) / f"{kind}_{seed:03d}" if out_dir is not None else None
    try:
        return run_trial(scenario, out_dir=trial_dir)
    except ValueError as error:  # a specimen the model refuses: recorded, not fatal
        return {"outcome": "error", "success": False, "seed": seed, "error": str(error),
                "drilling_time_s": None, "realtime_factor": None}


def summarize(results: Sequence[dict]) -> dict:
    n = len(results)
    rates = {f"{o}_rate": sum(r["outcome"] == o for r in results) / n for o in OUTCOMES}
    times = [r["drilling_time_s"] for r in results if r["success"]]
    ran = [r["realtime_factor"] for r in results if r["outcome"] != "error"]
    return {
        "n": n,
        **rates,
        "errors": sum(r["outcome"] == "error" for r in results),
        "mean_time_min": statistics.fmean(times) / 60.0 if times else None,
        "mean_realtime_factor": statistics.fmean(ran) if ran else None,
    }


def run_sweep(
    kind: str,
    trials: int,
    overrides: Sequence[str] = (),
    workers: int = 2,
    out_dir: Path | None = None,
    first_seed: int = 0,
) -> dict:
    seeds = range(first_seed, first_seed + trials)
    folder = str(out_dir) if out_dir is not None else None
    if workers <= 1:
        results = [run_one(kind, seed, overrides, folder) for seed in seeds]
    else:
        # A fresh process a trial: nothing cached by one trial slows the next one down.
        worker_overrides = [*SIDE_BY_SIDE_OVERRIDES, *overrides]
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers,
                                                    max_tasks_per_child=1) as pool:
            futures = [pool.submit(run_one, kind, s, worker_overrides, folder) for s in seeds]
            results = [future.result() for future in futures]
    report = {"kind": kind, "overrides": list(overrides), "summary": summarize(results),
              "trials": results}
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "sweep.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
