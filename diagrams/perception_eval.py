"""`craniodrill evaluate perception`: the paper's Table II for our system.

Image only against image + force, on the same held-out closed-loop trials, at each blur
level of the robustness test. Each trial runs the full perception (``perception.mode:
image_force``) with every camera frame blurred by a k x k Gaussian before the image
network (``perception.image_test_blur``; k = 0 is the original). The trial's own log
holds both estimates the planner could have been given at every 2 Hz sample, which is
what makes the comparison exact on the same data:

- *image only*: ``c_image`` (m points) up-sampled to the n points as fusion does. The
  progress bar never decreases, so this is exactly what fusion puts out without force.
- *image + force*: fusion's ``c`` (the paper's weighted sum with the LSTM, clipped,
  never decreasing).

**MAPE** (percentage points) is the mean of |c_est - c_true| x 100 over the n trajectory
points and the log's samples from the first cut (the first sample with any c_true > 0)
to the end of drilling (the supervisor's stop time), ``c_true`` the specimen's ground
truth at the points. **FPS**: frames a second the
perception could keep up with on this machine, from the blocks' own update times in the
trials (medians): image only 1 / t_image; image + force 1 / (t_image + r t_lstm), with
r = LSTM ticks per camera frame (20 Hz / 10 Hz = 2 by default).

Held-out seeds start at 9000 (the image dataset uses 1000+, the force dataset 2000+).
The numbers measure the software against its own specimen and camera models.
"""

from __future__ import annotations

import collections
import concurrent.futures
import json
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from craniodrill.perception.image_metrics import blur_key

BLUR_KERNELS = (0, 3, 5, 7)
FIRST_SEED = 9000
LOG_NAME = "signals.lcm"


def estimate_errors(
    c_image: np.ndarray, c_fused: np.ndarray, c_true: np.ndarray, keep: np.ndarray
) -> dict:
    """Absolute errors (percentage points) of the two estimates on the kept samples.

    ``c_image`` (k, m) progress-bar readings, ``c_fused`` and ``c_true`` (k, n), ``keep``
    (k,) bool. Returns {"image_only": (k', n) errors, "image_force": (k', n) errors}."""
    from craniodrill.systems.fusion import upsample_periodic

    n = c_true.shape[1]
    image_n = np.array([upsample_periodic(row, n) for row in c_image[keep]])
    return {
        "image_only": 100.0 * np.abs(image_n - c_true[keep]),
        "image_force": 100.0 * np.abs(c_fused[keep] - c_true[keep]),
    }


def trial_errors(log_path: Path, drilling_end_s: float) -> dict:
    """``estimate_errors`` from one image_force trial's signal log, samples from the first
    cut to the end of drilling."""
    from craniodrill.hardware.log_reader import read_signal_log

    log = read_signal_log(log_path)
    for name in ("c", "c_image", "c_true"):
        if name not in log:
            raise ValueError(f"{log_path}: no CRANIODRILL_{name.upper()} channel "
                             "(not an image-mode trial log?)")
    times, c_fused = log["c"]
    c_true = log["c_true"][1]
    touched = np.flatnonzero(c_true.max(axis=1) > 0.0)
    start = times[touched[0]] if touched.size else np.inf
    keep = (times >= start) & (times <= drilling_end_s + 1e-9)
    return estimate_errors(log["c_image"][1], c_fused, c_true, keep)


def _trial(kind: str, seed: int, kernel: int, overrides: Sequence[str], out_dir: str) -> dict:
    """One held-out trial at one blur level, with its errors (a picklable job)."""
    from craniodrill.diagrams.sweep import SIDE_BY_SIDE_OVERRIDES, run_one

    folder = Path(out_dir) / blur_key(kernel)
    # The worker stays off at any --workers: the FPS column times the network in process.
    summary = run_one(kind, seed, [
        "perception.mode=image_force", *SIDE_BY_SIDE_OVERRIDES,
        f"perception.image_test_blur={kernel}", *overrides, "simulation.log_lcm=true",
    ], str(folder))
    if summary["outcome"] == "error":
        raise ValueError(f"seed {seed}: {summary['error']}")
    errors = trial_errors(folder / f"{kind}_{seed:03d}" / LOG_NAME, summary["drilling_time_s"])
    return {
        "seed": seed, "kernel": kernel, "outcome": summary["outcome"],
        "samples": int(errors["image_only"].shape[0]),
        "sum_abs_error": {name: float(e.sum()) for name, e in errors.items()},
        "count": int(errors["image_only"].size),
        "mape": {name: float(e.mean()) if e.size else None for name, e in errors.items()},
        "image_completion_ms": summary.get("image_completion_ms"),
        "force_completion_ms": summary.get("force_completion_ms"),
    }


def evaluate_perception(
    kind: str,
    out_dir: Path,
    trials: int = 2,
    first_seed: int = FIRST_SEED,
    kernels: Sequence[int] = BLUR_KERNELS,
    overrides: Sequence[str] = (),
    workers: int = 2,
    lstm_ticks_per_frame: float = 2.0,
) -> dict:
    """Runs ``trials`` held-out trials per blur kernel and writes ``perception_eval.json``
    and ``perception_eval.md`` into ``out_dir`` (module docstring)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(kind, first_seed + t, k, list(overrides), str(out_dir))
            for k in kernels for t in range(trials)]
    if workers <= 1:
        results = [_trial(*job) for job in jobs]
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers,
                                                    max_tasks_per_child=1) as pool:
            results = [f.result() for f in [pool.submit(_trial, *job) for job in jobs]]
    report: dict = {"kind": kind}
    for name in ("image_only", "image_force"):
        report[name] = {"mape": {}}
        for kernel in kernels:
            runs = [r for r in results if r["kernel"] == kernel]
            total = sum(r["sum_abs_error"][name] for r in runs)
            count = sum(r["count"] for r in runs)
            # None: no trial cut anything before it stopped.
            report[name]["mape"][blur_key(kernel)] = total / count if count else None
    image_ms = _median_of(results, "image_completion_ms")
    lstm_ms = _median_of(results, "force_completion_ms")
    report["image_only"]["fps"] = 1e3 / image_ms if image_ms else None
    report["image_force"]["fps"] = (
        1e3 / (image_ms + lstm_ticks_per_frame * lstm_ms) if image_ms and lstm_ms else None
    )
    report.update({
        "seeds": list(range(first_seed, first_seed + trials)),
        "image_completion_ms": image_ms, "force_completion_ms": lstm_ms,
        "lstm_ticks_per_frame": lstm_ticks_per_frame,
        "fusion_lowers_mape_everywhere": all(
            image is not None and fused is not None and fused < image
            for image, fused in zip(report["image_only"]["mape"].values(),
                                    report["image_force"]["mape"].values(), strict=True)
        ),
        # One run scores both rows, so the loop's outcomes are those of image + force.
        "closed_loop_outcomes": dict(sorted(collections.Counter(
            r["outcome"] for r in results).items())),
        "trials": results,
        "overrides": list(overrides),
        "note": "simulated: held-out closed-loop trials of the project's specimen, camera "
                "and sensor models",
    })
    (out_dir / "perception_eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "perception_eval.md").write_text(markdown_table(report))
    return report


def _median_of(results: Sequence[dict], key: str) -> float | None:
    values = [r[key] for r in results if r.get(key) is not None]
    return statistics.median(values) if values else None


def markdown_table(report: dict) -> str:
    """The report as the paper's Table II (one kind)."""
    keys = list(report["image_only"]["mape"])
    lines = [
        f"MAPE (%) on {report['kind']}, held-out seeds {report['seeds']}",
        "",
        "| perception | " + " | ".join(keys) + " | FPS |",
        "|---" * (len(keys) + 2) + "|",
    ]
    for name, label in (("image_only", "image only"), ("image_force", "image + force")):
        row = report[name]
        fps = f"{row['fps']:.0f}" if row["fps"] else "-"
        mape = [f"{row['mape'][k]:.2f}" if row["mape"][k] is not None else "-" for k in keys]
        lines.append(f"| {label} | " + " | ".join(mape) + f" | {fps} |")
    outcomes = report.get("closed_loop_outcomes")
    if outcomes:
        lines += ["", "Closed-loop outcomes of these trials (fusion in the loop): " + ", ".join(
            f"{name} {count}" for name, count in outcomes.items())]
    return "\n".join(lines) + "\n"
