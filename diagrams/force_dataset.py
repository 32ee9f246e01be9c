"""Force datasets from simulated closed-loop trials (``craniodrill dataset force``).

As the paper did (Sec. III-B): seeded closed-loop trials without force fusion (the
paper's image-only trials; ``mode="oracle"`` drives the loop with ground-truth
completion instead, for tests and before the image network is trained), recording at
f = 20 Hz the 7 inputs Fx, Fy, Fz, x, y, z, v_z and the ground-truth completion at the
drill. The folder format is that of ``perception.force_lstm`` (its module docstring):
``DIR/index.json`` and one ``DIR/trials/tNNNN.npy`` (S x 8 float64) per trial, split
80/10/10 by trial (``diagrams.dataset.split_of_trials``).

How a trial is recorded: ``run_trial``'s ``tap`` adds a ``ForceRecorder`` that reads the
world's ``force_sensor.force``, the station's ``arm.tool_pose`` and the specimen's
``specimen.completion_true`` (``SpecimenState.point_completion``, the ground truth at the
n circle points; the port copies a vector, not the whole specimen state) and, in a
periodic unrestricted update at 20 Hz from t = 0 (the same ticks and update semantics
as the deployed ``ForceCompletion``), pushes the tick's features through the same
``ForceFeatureWindow`` and appends the row plus c at the drill, the circle point
nearest the tip (``systems.fusion.drill_index_of``). Rows after the supervisor's stop
(``drilling_time_s``: the retract) are dropped; a trial that runs to ``max_time_s``
keeps all of them.

The completion at the drill is not monotone in time: the drill moves one circle point
per tick, and neighbouring points differ (thickness varies along the circle); each
point's own completion never decreases.

Each trial also gets its own force-sensor seed (``force.seed`` = the trial's seed), so
the noise, drift and calibration differ between trials as between sessions on the bench.

Feed variation (``vary_v_z``, ``vary_exponent``; ``--vary-speed LO HI`` in um/s,
``--vary-exponent LO HI``): the thrust grows with the feed (``systems/specimen.py``), and
the planner's feed at a point is ``(1 - c) v_z``. Recorded at one v_z and driven by an
estimate close to the truth, the feed at a given truth is always the same, so a network
trained on it reads a slower feed (in the full system: the fused estimate running ahead)
as a deeper cut (README, *Table II for our system*). With these ranges each trial draws
its nominal ``planner.v_z`` uniformly and, oracle mode only, the oracle's
``perception.oracle_exponent`` log-uniformly (``trial_variation``, from the trial's
seed), so the feed at a given truth differs between trials; the draw is in the index entry.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, DiagramBuilder, EventStatus, LeafSystem, State

from craniodrill.diagrams.sweep import SIDE_BY_SIDE_OVERRIDES
from craniodrill.perception.force_lstm import CHANNELS, INDEX
from craniodrill.systems.force_completion import ForceFeatureWindow
from craniodrill.systems.fusion import drill_index_of

RATE_HZ = 20.0
MODES = ("image", "image_force", "oracle")


class ForceRecorder(LeafSystem):
    """Appends one dataset row per tick to ``rows`` (a Python list; a recorder owns one
    simulation, so the rows live on the system, not in the context).

    .. pydrake_system::

        name: force_recorder
        input_ports:
        - force
        - tip_pose
        - completion_true

    ``force`` (3, N), ``tip_pose`` (abstract RigidTransform X_R_tip), ``completion_true``
    (n, ground truth c_i). ``rows``: lists of 8 floats (the dataset columns);
    ``times``: the tick times, s.
    """

    def __init__(self, n: int, center: np.ndarray, rate_hz: float = RATE_HZ):
        super().__init__()
        self._n = int(n)
        self._center = np.asarray(center, dtype=float)[:2]
        self._features = ForceFeatureWindow(1, rate_hz, self._center)
        self.rows: list[list[float]] = []
        self.times: list[float] = []
        self._force = self.DeclareVectorInputPort("force", 3)
        self._tip_pose = self.DeclareAbstractInputPort(
            "tip_pose", AbstractValue.Make(RigidTransform())
        )
        self._truth = self.DeclareVectorInputPort("completion_true", self._n)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, 0.0, self._record)

    def _record(self, context: Context, state: State) -> EventStatus:
        tip = self._tip_pose.Eval(context).translation()
        features = self._features.push(self._force.Eval(context), tip)
        drill = drill_index_of(tip[:2], self._center, self._n)
        self.rows.append([*features, float(self._truth.Eval(context)[drill])])
        self.times.append(float(context.get_time()))
        return EventStatus.DidNothing()

    def table(self, until_s: float | None = None) -> np.ndarray:
        """The rows as an S x 8 array; with ``until_s``, only the ticks at or before it."""
        rows = np.array(self.rows, dtype=float).reshape(-1, len(CHANNELS))
        if until_s is None:
            return rows
        return rows[np.asarray(self.times) <= until_s + 1e-9]


def trial_variation(
    seed: int, vary_v_z: tuple[float, float] | None, vary_exponent: tuple[float, float] | None
) -> dict[str, float]:
    """The nominal v_z (m/s, uniform in ``vary_v_z``) and the oracle's exponent
    (log-uniform in ``vary_exponent``) of dataset trial ``seed``; the keys drawn only."""
    rng = np.random.default_rng([int(seed), 0xFEED])
    drawn: dict[str, float] = {}
    if vary_v_z is not None:
        drawn["planner.v_z"] = float(rng.uniform(*sorted(vary_v_z)))
    if vary_exponent is not None:
        low, high = np.log(sorted(vary_exponent))
        drawn["perception.oracle_exponent"] = float(np.exp(rng.uniform(low, high)))
    return drawn


def trial_overrides(kind: str, seed: int, mode: str, max_time_s: float) -> list[str]:
    """The scenario of dataset trial ``seed``: the seeded specimen, no force fusion."""
    from craniodrill.diagrams.sweep import seeded_overrides

    return [
        *seeded_overrides(kind, seed),
        f"perception.mode={mode}",
        f"force.seed={seed}",
        f"simulation.max_time_s={max_time_s}",
        "simulation.progress=false",
        "simulation.log_lcm=false",
    ]


def record_trial(
    kind: str, seed: int, trial: int, split: str, out_dir: str, mode: str, max_time_s: float,
    extra_overrides: tuple[str, ...] = (), variation: dict[str, float] | None = None,
) -> dict:
    """Runs one trial and writes its S x 8 table; returns its index entry (a picklable
    entry point for process pools). ``variation``: the trial's drawn keys
    (``trial_variation``), applied after ``extra_overrides``."""
    from craniodrill.diagrams.scenario import load_scenario
    from craniodrill.diagrams.trial import run_trial

    variation = dict(variation or {})
    scenario = load_scenario(
        overrides=[*trial_overrides(kind, seed, mode, max_time_s), *extra_overrides,
                   *(f"{key}={value!r}" for key, value in variation.items())]
    )
    planner = scenario.planner
    recorder = ForceRecorder(planner.n, np.asarray(planner.center))

    def add_recorder(builder: DiagramBuilder, sources: dict) -> dict:
        builder.AddNamedSystem("force_recorder", recorder)
        builder.Connect(sources["force_sensor.force"], recorder.GetInputPort("force"))
        builder.Connect(sources["arm.tool_pose"], recorder.GetInputPort("tip_pose"))
        builder.Connect(sources["specimen.completion_true"],
                        recorder.GetInputPort("completion_true"))
        return sources

    summary = run_trial(scenario, tap=add_recorder)
    stopped = summary["outcome"] != "timeout"
    table = recorder.table(summary["drilling_time_s"] if stopped else None)
    name = f"trials/t{trial:04d}.npy"
    np.save(Path(out_dir) / name, table)
    entry = {"file": name, "trial": trial, "seed": seed, "split": split, "rows": int(len(table)),
             "outcome": summary["outcome"], "drilling_time_s": summary["drilling_time_s"]}
    if variation:
        entry["variation"] = variation
    return entry


def _recorded_entries(out_dir: Path, kind: str, settings_now: dict) -> dict[int, dict]:
    """The trials an earlier run already recorded into ``out_dir`` with the same settings
    (by trial number), whose tables are on disk: a longer or interrupted recording
    resumes instead of starting over."""
    path = out_dir / INDEX
    if not path.is_file():
        return {}
    index = json.loads(path.read_text())
    settings = index.get("recorded_with", {})
    # Every setting but the count and the first seed (entries are matched by seed).
    keys = [key for key in settings_now if key not in ("trials", "first_seed")]
    if index.get("kind") != kind or any(settings.get(key) != settings_now[key] for key in keys):
        return {}
    return {entry["trial"]: entry for entry in index.get("trials", [])
            if (out_dir / entry["file"]).is_file()}


def record_force_dataset(
    kind: str,
    trials: int,
    out_dir: Path,
    first_seed: int = 2000,
    mode: str = "image",
    max_time_s: float = 600.0,
    workers: int = 2,
    progress: bool = True,
    overrides: tuple[str, ...] = (),
    vary_v_z: tuple[float, float] | None = None,
    vary_exponent: tuple[float, float] | None = None,
) -> dict:
    """Records ``trials`` seeded trials of ``kind`` into ``out_dir`` (module docstring);
    ``overrides`` (scenario ``key=value``) apply to every trial, ``vary_v_z`` (m/s) and
    ``vary_exponent`` draw a nominal v_z and an oracle exponent per trial. Trials an earlier run
    with the same settings left in ``out_dir`` are kept, not recorded again. Returns the
    index (also written to ``out_dir/index.json``)."""
    from craniodrill.diagrams.dataset import run_trial_jobs, split_of_trials

    if kind not in ("egg", "mouse"):
        raise ValueError(f"dataset: --kind must be egg or mouse, got {kind!r}")
    if trials < 1:
        raise ValueError(f"dataset: --trials must be at least 1, got {trials}")
    if mode not in MODES:
        raise ValueError(f"dataset: mode must be one of {', '.join(MODES)}, got {mode!r}")
    if not max_time_s > 0:
        raise ValueError(f"dataset: max_time_s must be positive, got {max_time_s}")
    if workers < 1:
        raise ValueError(f"dataset: --workers must be at least 1, got {workers}")
    if vary_v_z is not None and not all(v < 0 for v in vary_v_z):
        raise ValueError(f"dataset: --vary-speed must be two positive descent speeds, "
                         f"got {[-1e6 * v for v in vary_v_z]} um/s")
    if vary_exponent is not None:
        if mode != "oracle":
            raise ValueError("dataset: --vary-exponent needs --mode oracle (it bends the "
                             "oracle's reading)")
        if not all(e > 0 for e in vary_exponent):
            raise ValueError(f"dataset: --vary-exponent must be two positive exponents, "
                             f"got {list(vary_exponent)}")
    out_dir = Path(out_dir)
    (out_dir / "trials").mkdir(parents=True, exist_ok=True)
    splits = split_of_trials(trials, first_seed)
    # With several workers, each trial takes one core (the image network in the loop).
    threads = SIDE_BY_SIDE_OVERRIDES if workers > 1 else ()
    extra = (*threads, *overrides)
    settings = {"trials": trials, "first_seed": first_seed, "mode": mode,
                "max_time_s": max_time_s, "overrides": list(overrides)}
    if vary_v_z is not None:
        settings["vary_v_z"] = [float(v) for v in vary_v_z]
    if vary_exponent is not None:
        settings["vary_exponent"] = [float(e) for e in vary_exponent]
    recorded = _recorded_entries(out_dir, kind, settings)
    jobs = [(kind, first_seed + t, t, splits[t], str(out_dir), mode, max_time_s, extra,
             trial_variation(first_seed + t, vary_v_z, vary_exponent))
            for t in range(trials) if recorded.get(t, {}).get("seed") != first_seed + t]

    def write_index(new_entries: list[dict]) -> dict:
        done = {entry["trial"] for entry in new_entries}
        entries = [*new_entries, *({**entry, "split": splits[t]} for t, entry in recorded.items()
                                   if t < trials and t not in done
                                   and entry.get("seed") == first_seed + t)]
        entries.sort(key=lambda entry: entry["trial"])
        index = {
            "kind": kind,
            "rate_hz": RATE_HZ,
            "channels": list(CHANNELS),
            "trials": entries,
            "counts": {split: sum(e["split"] == split for e in entries)
                       for split in ("train", "val", "test")},
            "rows": int(sum(e["rows"] for e in entries)),
            "complete": len(entries) == trials,
            "recorded_with": settings,
            "note": "simulated: force and ground truth of the project's specimen and sensor models",
        }
        # Written after every trial (through a temporary file, so a reader never sees half
        # of it): an interrupted recording resumes from what it kept.
        temporary = out_dir / (INDEX + ".tmp")
        temporary.write_text(json.dumps(index, indent=1) + "\n")
        temporary.replace(out_dir / INDEX)
        return index

    entries = run_trial_jobs(record_trial, jobs, workers, f"force dataset {kind}", progress,
                             on_result=write_index)
    index = write_index(entries)
    return index
