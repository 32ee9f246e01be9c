"""Per-trial report: a simulated run's signal log drawn as PNGs and one HTML page.

``write_trial_report(run_dir)`` reads ``run_dir/signals.lcm`` and ``summary.json`` (what
``craniodrill simulate`` and every sweep trial write) and writes ``run_dir/report/``:

- ``progress.png``: the paper's progress bar (completion along the circle, Sec. III-A)
  as a strip per time, stacked over the trial: the controller's fused estimate ``c``
  and the specimen's ground truth, and the stop criterion's progress (the fraction of
  points at or above the stop level) with the estimate's and the truth's mean.
- ``snapshots.png``: the completion map around the circle at six moments, estimate
  (outer ring) against truth (inner ring).
- ``force.png``: the force landscape of the last full turn against the angle along the
  circle (paper Fig. 5 b), with the LSTM's prediction for the point just ahead of the
  drill and the truth there; and that prediction against the truth over the trial.
- ``depth.png``: the planned height of eight evenly spaced points and the tip height
  against time; and each of those points' depth below its height at first contact
  (first completion above 0, the truth's where the log has it) with the membrane's
  deflection.
- ``index.html``: the outcome (every summary key) and the four figures.

Everything is drawn from the log, so a report can be made after the fact for any run
(``craniodrill report RUN_DIR``). Simulated runs measure the software against the
project's own specimen model; the page says so.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from craniodrill.hardware.log_reader import read_signal_log

REPORT_DIR = "report"
FIGURES = ("progress.png", "snapshots.png", "force.png", "depth.png")
SNAPSHOTS = 6
DEPTH_POINTS = 8


class ReportError(ValueError):
    """A run folder a report cannot be made from (the message names the file)."""


def _load(run_dir: Path) -> tuple[dict, dict]:
    signals_path, summary_path = run_dir / "signals.lcm", run_dir / "summary.json"
    for path in (signals_path, summary_path):
        if not path.is_file():
            raise ReportError(f"{path}: missing (a report needs a simulated run's folder)")
    try:
        summary = json.loads(summary_path.read_text())
    except json.JSONDecodeError as error:
        raise ReportError(f"{summary_path}: not JSON ({error})") from None
    signals = read_signal_log(signals_path)
    missing = [name for name in ("tip", "force", "status", "c", "z_points") if name not in signals]
    if missing:
        raise ReportError(f"{signals_path}: no {', '.join(missing)} signal(s) in the log")
    return signals, summary


def circle_center(tip_xy: np.ndarray) -> np.ndarray:
    """The circle's centre from the tip's path: the algebraic least-squares circle
    through the points (x² + y² = 2 a x + 2 b y + r² - a² - b²), exact for points on a
    circle however much of it they cover."""
    x, y = tip_xy[:, 0], tip_xy[:, 1]
    design = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    (a, b, _), *_ = np.linalg.lstsq(design, x * x + y * y, rcond=None)
    return np.array([a, b])


def point_angles_deg(n: int) -> np.ndarray:
    """Angle of trajectory point i about the centre, deg (``fusion.drill_index_of``:
    point i sits at -180 + 360 i / n)."""
    return -180.0 + 360.0 * np.arange(n) / n


def stop_progress(c: np.ndarray, level: float = 0.85) -> np.ndarray:
    """(k,) fraction of the n points at or above ``level`` in each row of c (k, n)."""
    return np.mean(c >= level, axis=1)


def depth_below_contact(z: np.ndarray, completion: np.ndarray,
                        threshold: float = 0.0) -> np.ndarray:
    """(k,) how far a point's planned height ``z`` (k,) went below its height at first
    contact, the first sample whose ``completion`` (k,) exceeds ``threshold``; NaN
    before contact."""
    touched = np.nonzero(completion > threshold)[0]
    depth = np.full(len(z), np.nan)
    if len(touched):
        first = touched[0]
        depth[first:] = z[first] - z[first:]
    return depth


def force_landscape(tip: np.ndarray, force: np.ndarray, center: np.ndarray,
                    turn_s: float, t: np.ndarray) -> dict:
    """The last full turn's force against the angle along the circle: ``angle_deg``
    (unwrapped from the turn's start), ``force`` (k, 3) and ``t`` (k,)."""
    if len(t) == 0 or t[-1] - t[0] < turn_s:
        chosen = np.ones(len(t), dtype=bool)
    else:
        chosen = t > t[-1] - turn_s  # one turn, its first angle not twice
    phi = np.degrees(np.unwrap(np.arctan2(tip[chosen, 1] - center[1],
                                          tip[chosen, 0] - center[0])))
    return {"angle_deg": phi - (phi[0] if len(phi) else 0.0), "force": force[chosen],
            "t": t[chosen]}


def lstm_against_truth(signals: dict) -> dict | None:
    """The LSTM's prediction for the point one ahead of the drill (``c_force[0]``, at
    ``drill_index + 1``) and the truth there, at each slow sample with a valid window;
    None for a run without the force network or the truth."""
    if not {"c_force", "c_force_valid", "drill_index", "c_true"} <= set(signals):
        return None
    t, c_force = signals["c_force"]
    valid = signals["c_force_valid"][1][:, 0] > 0.5
    index = signals["drill_index"][1][:, 0].astype(int)
    truth = signals["c_true"][1]
    n = truth.shape[1]
    ahead = (index + 1) % n
    return {"t": t[valid], "predicted": c_force[valid, 0],
            "truth": truth[np.nonzero(valid)[0], ahead[valid]]}


def _figures(signals: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_slow, c = signals["c"]
    n = c.shape[1]
    truth = signals.get("c_true")
    t_fast, tip = signals["tip"]
    status = signals["status"][1]
    drilling = status[:, 0] < 0.5
    center = circle_center(tip[drilling, :2] if drilling.sum() > 10 else tip[:, :2])
    extent = [t_slow[0], t_slow[-1], -180.0, 180.0]

    # Progress: strips over time.
    rows = 3 if truth is not None else 2
    figure, axes = plt.subplots(rows, 1, figsize=(10, 2.6 * rows), sharex=True,
                                constrained_layout=True)
    strips = [("controller's estimate c", c)]
    if truth is not None:
        strips.append(("ground truth (specimen model)", truth[1]))
    for axis, (title, values) in zip(axes, strips, strict=False):
        image = axis.imshow(values.T, aspect="auto", origin="lower", extent=extent,
                            vmin=0.0, vmax=1.0, cmap="viridis", interpolation="nearest")
        axis.set_ylabel("angle [deg]")
        axis.set_title(f"progress bar over time: {title}")
    figure.colorbar(image, ax=axes[: len(strips)], label="completion")
    axis = axes[-1]
    axis.plot(signals["status"][0], status[:, 2], label="stop criterion's progress (c >= 0.85)")
    axis.plot(t_slow, c.mean(axis=1), label="mean estimate")
    if truth is not None:
        axis.plot(truth[0], truth[1].mean(axis=1), "--", label="mean truth")
        axis.plot(truth[0], stop_progress(truth[1]), ":", label="truth >= 0.85")
    axis.axhline(0.8, color="grey", lw=0.8)
    axis.set_ylim(0, 1.02)
    axis.set_xlabel("time [s]")
    axis.legend(loc="upper left", fontsize=8)
    figure.savefig(out / "progress.png", dpi=90)
    plt.close(figure)

    # Snapshots: rings around the circle.
    figure, axes = plt.subplots(1, SNAPSHOTS, figsize=(2.6 * SNAPSHOTS, 3.0),
                                subplot_kw={"projection": "polar"}, constrained_layout=True)
    picks = np.linspace(0, len(t_slow) - 1, SNAPSHOTS).round().astype(int)
    edges = np.radians(np.append(point_angles_deg(n), 180.0) - 180.0 / n)
    for axis, k in zip(axes, picks, strict=True):
        rings = [c[k]] + ([truth[1][k]] if truth is not None else [])
        radii = [1.0, 0.75, 0.5][: len(rings) + 1]
        mesh = axis.pcolormesh(edges, radii[::-1], np.array(rings[::-1]), vmin=0, vmax=1,
                               cmap="viridis", shading="flat")
        axis.set_ylim(0, 1)
        axis.set_yticks([])
        axis.set_xticks([])
        axis.set_title(f"t = {t_slow[k]:.0f} s", fontsize=9)
    figure.colorbar(mesh, ax=axes, shrink=0.7, label="completion")
    figure.suptitle("completion around the circle: estimate (outer), truth (inner)",
                    fontsize=10)
    figure.savefig(out / "snapshots.png", dpi=90)
    plt.close(figure)

    # Force: landscape of the last turn, and the LSTM against the truth.
    t_force, force = signals["force"]
    landscape = force_landscape(tip[drilling], force[drilling], center, 16.0,
                                t_force[drilling])
    lstm = lstm_against_truth(signals)
    figure, axes = plt.subplots(2, 1, figsize=(10, 6), constrained_layout=True)
    for column, label in enumerate(("Fx", "Fy", "Fz")):
        axes[0].plot(landscape["angle_deg"], landscape["force"][:, column], lw=0.8,
                     label=label)
    axes[0].set_xlabel("angle along the last full turn [deg]")
    axes[0].set_ylabel("force in F_R [N]")
    if len(landscape["t"]):
        axes[0].set_title(f"force landscape, t = {landscape['t'][0]:.0f}-"
                          f"{landscape['t'][-1]:.0f} s")
    axes[0].legend(loc="upper right", fontsize=8)
    if lstm is not None and len(lstm["t"]):
        axes[1].plot(lstm["t"], lstm["predicted"], ".", ms=3, label="LSTM, 1 point ahead")
        axes[1].plot(lstm["t"], lstm["truth"], ".", ms=3, label="truth there")
        axes[1].legend(loc="upper left", fontsize=8)
    else:
        axes[1].text(0.5, 0.5, "no force network in this run (perception.mode)",
                     ha="center", va="center", transform=axes[1].transAxes)
    axes[1].set_ylim(-0.02, 1.02)
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("completion")
    figure.savefig(out / "force.png", dpi=90)
    plt.close(figure)

    # Depth per point.
    t_z, z_points = signals["z_points"]
    figure, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True, constrained_layout=True)
    picks = np.linspace(0, n, DEPTH_POINTS, endpoint=False).astype(int)
    contact_source = truth[1] if truth is not None else c
    for i in picks:
        label = f"point {i} ({point_angles_deg(n)[i]:.0f} deg)"
        axes[0].plot(t_z, (z_points[:, i] - z_points[0, i]) * 1e6, lw=0.9, label=label)
        axes[1].plot(t_z, depth_below_contact(z_points[:, i], contact_source[:, i]) * 1e6,
                     lw=0.9, label=label)
    axes[0].plot(t_fast, (tip[:, 2] - tip[0, 2]) * 1e6, color="black", lw=0.4, alpha=0.5,
                 label="tip")
    axes[0].set_ylabel("height from the start [um]")
    axes[0].set_title("planned height per point (z_planner) and the tip")
    axes[0].legend(loc="lower left", fontsize=7, ncol=3)
    if "membrane_depth" in signals:
        t_m, membrane = signals["membrane_depth"]
        axes[1].plot(t_m, membrane[:, 0] * 1e6, color="red", lw=1.2, label="membrane pressed")
    axes[1].set_ylabel("depth [um]")
    axes[1].set_xlabel("time [s]")
    axes[1].set_title("planned depth below first contact (completion > 0"
                      + (", truth" if truth is not None else ", estimate") + ")")
    axes[1].legend(loc="upper left", fontsize=7, ncol=3)
    figure.savefig(out / "depth.png", dpi=90)
    plt.close(figure)


def _page(summary: dict, run_dir: Path) -> str:
    rows = "\n".join(
        f"<tr><th>{html.escape(str(key))}</th><td>{html.escape(json.dumps(value))}</td></tr>"
        for key, value in summary.items())
    outcome = html.escape(str(summary.get("outcome", "?")))
    images = "\n".join(f'<h2>{name[:-4]}</h2><img src="{name}" alt="{name}">'
                       for name in FIGURES)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>craniodrill trial: {outcome}</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}}
img{{max-width:100%}}th{{text-align:left;padding-right:1em}}</style></head><body>
<h1>craniodrill trial: {outcome}</h1>
<p>{html.escape(str(run_dir))}. Simulated: this measures the software against the
project's own specimen model, not real eggs or mice.</p>
<table>{rows}</table>
{images}
</body></html>
"""


def write_trial_report(run_dir: str | Path) -> list[Path]:
    """Writes ``run_dir/report/`` (the four PNGs and ``index.html``); returns their paths."""
    run_dir = Path(run_dir)
    signals, summary = _load(run_dir)
    out = run_dir / REPORT_DIR
    out.mkdir(parents=True, exist_ok=True)
    _figures(signals, out)
    (out / "index.html").write_text(_page(summary, run_dir))
    return [out / name for name in (*FIGURES, "index.html")]
