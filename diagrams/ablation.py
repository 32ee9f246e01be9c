"""``craniodrill ablation``: the paper's ablation (Sec. V, Fig. 9) over seeded specimens.

Four settings, each over the same N seeded specimens (``sweep.seeded_overrides``):

==============  ===========================================  ==========================
name            perception                                   online plane fitting
==============  ===========================================  ==========================
``image_only``  image network only (the baseline)            off
``image_force`` image + force LSTM, fused                    off
``image_plane`` image network only                           on
``full``        image + force LSTM, fused                    on
==============  ===========================================  ==========================

Per setting: the share of each outcome (success, under-drill, model-induced and
intervened over-drill, timeout), the mean drilling time of the successful trials, and
Welch's t-test (``scipy.stats.ttest_ind``, unequal variances) of those times against the
baseline's (None where either has fewer than two successes). Mice run ``full`` only
unless ``settings`` says otherwise, as in the paper.

Executors (``run_trials``): a local process pool (a fresh process a trial, one torch
thread and one BLAS thread each), or a dask.distributed cluster at ``executor``
(``tcp://host:port``; the workers need this package installed), where each trial is one
task. A trial is a pure
function of its seed and overrides, so both give the same results.

Outputs in ``out_dir``: ``ablation.json``, ``ablation.md`` and ``ablation.csv`` (one row a
setting), ``ablation.png`` (success share per setting, and box plots of the successful
trials' drilling times, like the paper's Fig. 9), and one folder a setting with a folder
a trial (``summary.json``, ``signals.lcm``). Simulated results measure the software
against its own specimen model, not real eggs or mice.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import json
import os
import statistics
from collections.abc import Sequence
from pathlib import Path

from craniodrill.diagrams.sweep import OUTCOMES, SIDE_BY_SIDE_OVERRIDES, run_one

SETTINGS: dict[str, tuple[str, ...]] = {
    "image_only": ("perception.mode=image", "planner.plane_fit=false"),
    "image_force": ("perception.mode=image_force", "planner.plane_fit=false"),
    "image_plane": ("perception.mode=image", "planner.plane_fit=true"),
    "full": ("perception.mode=image_force", "planner.plane_fit=true"),
}
BASELINE = "image_only"
DEFAULT_SETTINGS = {"egg": tuple(SETTINGS), "mouse": ("full",)}
NOTE = "simulated: measures the software against its own specimen model"


def run_trials(tasks: Sequence[tuple[str, int, Sequence[str], str | None]], workers: int = 2,
               executor: str | None = None, in_process: bool = True) -> list[dict]:
    """``run_one(kind, seed, overrides, out_dir)`` for each task, in order: on the dask
    cluster at ``executor``, else in a pool of ``workers`` processes (in this process
    when ``workers`` <= 1 and ``in_process``: the benchmark's 1-worker peer uses a pool
    of one, so that both pay the same process start-up)."""
    if executor is not None:
        from distributed import Client

        with Client(executor) as client:
            futures = [client.submit(run_one, *task, pure=False) for task in tasks]
            return client.gather(futures)
    if workers <= 1 and in_process:
        return [run_one(*task) for task in tasks]
    with _one_blas_thread(), concurrent.futures.ProcessPoolExecutor(
            max_workers=max(1, workers), max_tasks_per_child=1) as pool:
        return [future.result() for future in [pool.submit(run_one, *task) for task in tasks]]


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _one_blas_thread():
    """One BLAS thread in each pool worker (the pool's unit is a core: W workers with
    numpy's default of a thread a core would oversubscribe the machine W times), unless
    the caller set these variables. The workers are spawned processes (the pool's
    ``max_tasks_per_child`` needs spawn), so they read the environment at start."""
    unset = [name for name in BLAS_THREAD_VARIABLES if name not in os.environ]
    os.environ.update({name: "1" for name in unset})
    try:
        yield
    finally:
        for name in unset:
            os.environ.pop(name, None)


def setting_row(results: Sequence[dict]) -> dict:
    """One setting's figures from its trials' summaries (``ablation.json``'s keys)."""
    n = len(results)
    times = [r["drilling_time_s"] / 60.0 for r in results if r["success"]]
    # Every trial that stopped itself (the criterion or a protective stop): with few
    # successes, the time a setting takes to reach its stop says more than theirs.
    stopped = [r["drilling_time_s"] / 60.0 for r in results
               if r.get("stop_reason") not in (None, "none") and r["outcome"] != "timeout"
               and r.get("drilling_time_s") is not None]
    return {
        "n": n,
        "success_rate": sum(r["success"] for r in results) / n,
        **{f"{outcome}_rate": sum(r["outcome"] == outcome for r in results) / n
           for outcome in OUTCOMES if outcome != "success"},
        "errors": sum(r["outcome"] == "error" for r in results),
        "mean_time_min": statistics.fmean(times) if times else None,
        "times_min": times,
        "mean_time_stopped_min": statistics.fmean(stopped) if stopped else None,
        "seeds": [r.get("seed") for r in results],
        "outcomes": [r["outcome"] for r in results],
    }


def time_p_value(times: Sequence[float], baseline: Sequence[float]) -> float | None:
    """Welch's two-sided t-test p-value of ``times`` against ``baseline`` (None with
    fewer than two values on either side)."""
    if len(times) < 2 or len(baseline) < 2:
        return None
    from scipy import stats

    return float(stats.ttest_ind(times, baseline, equal_var=False).pvalue)


RUN_FILE = "run.json"  # what an ablation folder was started with (checked on --resume)


def _trial_summary(setting_dir: Path, kind: str, seed: int) -> Path:
    return setting_dir / f"{kind}_{seed:03d}" / "summary.json"  # sweep.run_one's folder


def _check_resume(out_dir: Path, started_with: dict) -> None:
    path = out_dir / RUN_FILE
    if path.is_file():
        before = json.loads(path.read_text())
        changed = [key for key in ("kind", "overrides") if before.get(key) != started_with[key]]
        if changed:
            raise ValueError(f"{path}: --resume with other {', '.join(changed)} than the run "
                             f"there ({before}); use another --out")


def run_ablation(kind: str, trials: int, out_dir: Path, settings: Sequence[str] | None = None,
                 workers: int = 2, executor: str | None = None, first_seed: int = 0,
                 overrides: Sequence[str] = (), resume: bool = False) -> dict:
    """Runs every setting over seeds ``first_seed`` … and writes the report files.

    Trials go seed by seed, every setting of a seed before the next seed, so an
    interrupted run has the same seeds in each setting. ``resume``: a trial whose folder
    already holds a ``summary.json`` is read instead of run (an interrupted run, or one
    with fewer trials, extended); the folder's ``run.json`` must name the same kind and
    overrides."""
    settings = tuple(settings or DEFAULT_SETTINGS[kind])
    unknown = [name for name in settings if name not in SETTINGS]
    if unknown:
        raise ValueError(f"--settings: unknown {unknown}; the settings are {list(SETTINGS)}")
    started_with = {"kind": kind, "overrides": list(overrides)}
    if resume:
        _check_resume(out_dir, started_with)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RUN_FILE).write_text(json.dumps(started_with, indent=2) + "\n")
    seeds = range(first_seed, first_seed + trials)
    # One torch thread a trial wherever trials run side by side (the caller's win).
    threads = list(SIDE_BY_SIDE_OVERRIDES) if executor or workers > 1 else []
    order = [(name, seed) for seed in seeds for name in settings]
    results: dict[tuple[str, int], dict] = {}
    if resume:
        for name, seed in order:
            path = _trial_summary(out_dir / name, kind, seed)
            if path.is_file():
                results[(name, seed)] = json.loads(path.read_text())
    pending = [key for key in order if key not in results]
    tasks = [(kind, seed, [*threads, *SETTINGS[name], *overrides], str(out_dir / name))
             for name, seed in pending]
    results.update(zip(pending, run_trials(tasks, workers, executor), strict=True))
    rows = {name: setting_row([results[(name, seed)] for seed in seeds]) for name in settings}
    baseline = rows.get(BASELINE)
    for row in rows.values():
        row["time_p_value_vs_baseline"] = (
            time_p_value(row["times_min"], baseline["times_min"]) if baseline else None)
    report = {"kind": kind, "trials": trials, "first_seed": first_seed,
              "baseline": BASELINE if baseline else None, "overrides": list(overrides),
              "executor": executor or f"process pool ({workers} workers)",
              "resumed_trials": len(order) - len(pending),
              "settings": rows, "note": NOTE}
    (out_dir / "ablation.json").write_text(json.dumps(report, indent=2) + "\n")
    write_tables(report, out_dir)
    plot_ablation(report, out_dir / "ablation.png")
    return report


COLUMNS = (("setting", "setting"), ("n", "n"), ("success_rate", "success"),
           ("under_drill_rate", "under-drill"), ("over_drill_model_rate", "over-drill (model)"),
           ("over_drill_intervened_rate", "over-drill (intervened)"),
           ("timeout_rate", "timeout"), ("mean_time_min", "mean time of successes (min)"),
           ("time_p_value_vs_baseline", "p (time vs image_only)"),
           ("mean_time_stopped_min", "mean time to the stop, all trials (min)"))


def _cell(key: str, value) -> str:
    if value is None:
        return "-"
    if key.endswith("_rate"):
        return f"{100 * value:.0f} %"
    if isinstance(value, float):
        return f"{value:.3g}" if key.startswith("time_p") else f"{value:.2f}"
    return str(value)


def write_tables(report: dict, out_dir: Path) -> None:
    """``ablation.md`` (a markdown table) and ``ablation.csv`` (raw numbers)."""
    rows = [{"setting": name, **row} for name, row in report["settings"].items()]
    lines = ["| " + " | ".join(title for _, title in COLUMNS) + " |",
             "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_cell(key, row.get(key)) for key, _ in COLUMNS) + " |"
              for row in rows]
    (out_dir / "ablation.md").write_text(
        f"Ablation, {report['kind']}, {report['trials']} seeded specimens a setting (seeds "
        f"{report['first_seed']}-{report['first_seed'] + report['trials'] - 1}); "
        f"{report['note']}.\n\n" + "\n".join(lines) + "\n")
    with open(out_dir / "ablation.csv", "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow([key for key, _ in COLUMNS])
        writer.writerows([[row.get(key) for key, _ in COLUMNS] for row in rows])


def plot_ablation(report: dict, path: Path) -> None:
    """Success share per setting (bars) and the successful trials' drilling times (box
    plots), side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["settings"])
    rows = [report["settings"][name] for name in names]
    figure, (bars, boxes) = plt.subplots(1, 2, figsize=(10, 4))
    bars.bar(names, [100 * row["success_rate"] for row in rows], color="tab:green")
    bars.set_ylim(0, 100)
    bars.set_ylabel("success (%)")
    bars.set_title(f"{report['kind']}: {report['trials']} specimens a setting")
    boxes.boxplot([row["times_min"] or [float("nan")] for row in rows])
    boxes.set_xticks(range(1, len(names) + 1), names)
    boxes.set_ylabel("drilling time of successes (min)")
    boxes.set_title("drilling time")
    for axis in (bars, boxes):
        axis.tick_params(axis="x", labelrotation=20)
    figure.text(0.5, 0.01, NOTE, ha="center", fontsize=8, color="gray")
    figure.tight_layout(rect=(0, 0.04, 1, 1))
    figure.savefig(path, dpi=100)
    plt.close(figure)
