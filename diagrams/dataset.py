"""Image datasets from simulated trials (``craniodrill dataset image``).

Each trial is a seeded specimen (``sweep.seeded_overrides``: tilt, curvature, thickness)
drilled in oracle mode with the microscope camera on; its own camera nuisances are drawn
per trial (optics blur, camera seed: lighting, white balance, exposure, dust), and a frame
is kept every ``frame_period_s`` of simulated time, with its ground-truth 6-class RGB mask
(``perception.annotation.CLASS_COLOURS``). The folder then holds, as the issue-4 contract
says (``perception/image_training.py`` reads it; a labelling tool's export can too):

    DIR/index.json      kind, image size, colour table, one entry per frame
    DIR/frames/*.png    RGB frames
    DIR/masks/*.png     6-class RGB masks, same size

A frame's entry: ``image``, ``mask`` (paths relative to DIR), ``trial``, ``split``,
``seed``, ``time_s``, ``circle_px`` (projected circle centre and radius, px) and
``ring_half_width_px``. The split is 80/10/10 by trial (never by frame: frames of one
trial are near-duplicates), drawn from a seeded permutation of the trials. The paper's
augmentations (flip, rotate, crop, brightness/contrast) are applied at training time.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from craniodrill.perception.annotation import CLASS_COLOURS

INDEX = "index.json"


def split_of_trials(trials: int, seed: int = 0) -> list[str]:
    """``train``/``val``/``test`` for each trial index, 80/10/10 (at least one val and one
    test trial once there are three or more)."""
    order = np.random.default_rng(seed).permutation(trials)
    n_test = max(int(round(0.1 * trials)), 1 if trials >= 3 else 0)
    n_val = max(int(round(0.1 * trials)), 1 if trials >= 3 else 0)
    split = ["train"] * trials
    for rank, trial in enumerate(order):
        if rank < n_test:
            split[trial] = "test"
        elif rank < n_test + n_val:
            split[trial] = "val"
    return split


def trial_overrides(kind: str, seed: int) -> list[str]:
    """The specimen and camera nuisances of dataset trial ``seed``."""
    from craniodrill.diagrams.sweep import seeded_overrides

    rng = np.random.default_rng(np.random.SeedSequence([seed, 4099]))
    blur = rng.choice([0.0, 0.5, 0.8, 1.2, 1.8], p=[0.2, 0.3, 0.2, 0.2, 0.1])
    return [
        *seeded_overrides(kind, seed),
        "perception.mode=oracle",
        "perception.camera_in_oracle=true",
        f"perception.camera.blur_sigma_px={blur:.2f}",
        f"perception.camera.seed_offset={int(rng.integers(0, 10_000))}",
    ]


def record_trial(
    kind: str, seed: int, trial: int, split: str, out_dir: str, frame_period_s: float,
    max_time_s: float, overrides: Sequence[str] = (),
) -> list[dict]:
    """Runs one trial and writes its frames and masks; returns their index entries (a
    picklable entry point for process pools). ``overrides`` (scenario ``key=value``)
    come after the trial's own, so they may change any key but the frame rate, the time
    limit, the progress bar and the LCM log, which are this recorder's."""
    from craniodrill.diagrams.scenario import load_scenario
    from craniodrill.diagrams.trial import run_trial

    scenario = load_scenario(overrides=[
        *trial_overrides(kind, seed),
        *overrides,
        f"perception.camera.rate_hz={1.0 / frame_period_s}",
        f"simulation.max_time_s={max_time_s}",
        "simulation.progress=false",
        "simulation.log_lcm=false",
    ])
    root_dir = Path(out_dir)
    entries: list[dict] = []
    seen = {"frames": 0}

    def save_new_frame(trial_diagram, root_context) -> None:
        camera = trial_diagram.world.camera
        if camera.frames_rendered == seen["frames"]:
            return
        seen["frames"] = camera.frames_rendered
        frame = camera.frame(camera.GetMyContextFromRoot(root_context))
        name = f"t{trial:04d}_f{len(entries):04d}.png"
        for folder, pixels in (("frames", frame.rgb), ("masks", frame.annotation)):
            bgr = cv2.cvtColor(np.ascontiguousarray(pixels), cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(root_dir / folder / name), bgr):
                raise OSError(f"dataset: could not write {root_dir / folder / name}")
        cx, cy, radius = camera.model.circle_px()
        entries.append({
            "image": f"frames/{name}", "mask": f"masks/{name}", "trial": trial,
            "split": split, "seed": seed, "time_s": round(float(frame.time_s), 3),
            "circle_px": [float(cx), float(cy), float(radius)],
            "ring_half_width_px": float(camera.model.ring_half_width_px()),
        })

    run_trial(scenario, on_chunk=save_new_frame)
    return entries


def run_trial_jobs(
    record, jobs: Sequence[tuple], workers: int, description: str, progress: bool = True,
    on_result=None,
) -> list:
    """``record(*job)`` for each job, in order: in this process (workers <= 1) or a fresh
    process a trial (nothing cached by one trial slows the next), with a progress bar.
    ``on_result(results_so_far)``, if given, runs after each trial (to write an index as
    it goes, so that an interrupted recording keeps what it has)."""
    results = []
    with tqdm(total=len(jobs), unit="trial", disable=not progress, file=sys.stderr,
              desc=description) as bar:
        if workers <= 1:
            for job in jobs:
                results.append(record(*job))
                bar.update()
                if on_result is not None:
                    on_result(results)
        else:
            with ProcessPoolExecutor(workers, max_tasks_per_child=1) as pool:
                for result in pool.map(record, *zip(*jobs, strict=True)):
                    results.append(result)
                    bar.update()
                    if on_result is not None:
                        on_result(results)
    return results


def record_image_dataset(
    kind: str,
    trials: int,
    out_dir: Path,
    first_seed: int = 1000,
    frame_period_s: float = 4.0,
    max_time_s: float = 400.0,
    workers: int = 2,
    progress: bool = True,
    overrides: Sequence[str] = (),
) -> dict:
    """Records ``trials`` seeded trials of ``kind`` into ``out_dir`` (module docstring);
    returns the index (also written to ``out_dir/index.json``). ``overrides`` (scenario
    ``key=value``) apply to every trial, e.g. a later stop so that more frames show the
    groove cut through."""
    if kind not in ("egg", "mouse"):
        raise ValueError(f"dataset: --kind must be egg or mouse, got {kind!r}")
    if trials < 1:
        raise ValueError(f"dataset: --trials must be at least 1, got {trials}")
    out_dir = Path(out_dir)
    for folder in ("frames", "masks"):
        (out_dir / folder).mkdir(parents=True, exist_ok=True)
    splits = split_of_trials(trials, first_seed)
    overrides = tuple(overrides)
    jobs = [(kind, first_seed + t, t, splits[t], str(out_dir), frame_period_s, max_time_s,
             overrides) for t in range(trials)]
    frames = [entry for entries in run_trial_jobs(record_trial, jobs, workers,
                                                  f"dataset {kind}", progress)
              for entry in entries]
    index = make_index(kind, frames, _image_size(out_dir, frames))
    index["recorded_with"] = {"trials": trials, "first_seed": first_seed,
                              "frame_period_s": frame_period_s, "max_time_s": max_time_s,
                              "overrides": list(overrides)}
    (out_dir / INDEX).write_text(json.dumps(index, indent=1) + "\n")
    return index


def merge_image_datasets(sources: Sequence[str | Path], out_dir: str | Path) -> dict:
    """One dataset of several recorded ones, without copying a frame: ``out_dir/index.json``
    lists every source's frames with paths relative to ``out_dir``, trials renumbered to
    stay distinct, and each frame's split kept (a trial stays in the split its recording
    gave it). The sources must be of one kind and image size; returns the index."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames: list[dict] = []
    merged_from, kinds, sizes = [], set(), set()
    first_trial = 0
    for source in map(Path, sources):
        path = source / INDEX
        if not path.is_file():
            raise ValueError(f"dataset merge: {path}: no dataset")
        index = json.loads(path.read_text())
        kinds.add(index["kind"])
        sizes.add(tuple(index["image_size"]))
        trials = {frame["trial"] for frame in index["frames"]}
        renumber = {trial: first_trial + rank for rank, trial in enumerate(sorted(trials))}
        prefix = Path(os.path.relpath(source.resolve(), out_dir.resolve()))
        for frame in index["frames"]:
            frames.append({**frame, "image": str(prefix / frame["image"]),
                           "mask": str(prefix / frame["mask"]),
                           "trial": renumber[frame["trial"]]})
        first_trial += len(trials)
        # "dir" as given (for the commands that reproduce it), "path" from out_dir.
        merged_from.append({"dir": str(source), "path": str(prefix),
                            "recorded_with": index.get("recorded_with")})
    if len(kinds) > 1 or len(sizes) > 1:
        raise ValueError(f"dataset merge: the sources mix kinds {sorted(kinds)} or image "
                         f"sizes {sorted(sizes)}")
    index = make_index(kinds.pop(), frames, list(sizes.pop()))
    index["merged_from"] = merged_from
    (out_dir / INDEX).write_text(json.dumps(index, indent=1) + "\n")
    return index


def make_index(kind: str, frames: Sequence[dict], image_size: Sequence[int]) -> dict:
    frames = sorted(frames, key=lambda entry: entry["image"])
    return {
        "kind": kind,
        "image_size": list(image_size),
        "colour_table": {name: list(colour) for name, colour in CLASS_COLOURS.items()},
        "frames": frames,
        "counts": {split: sum(f["split"] == split for f in frames)
                   for split in ("train", "val", "test")},
        "note": "simulated: frames of the project's specimen and camera models",
    }


def _image_size(out_dir: Path, frames: Sequence[dict]) -> list[int]:
    if not frames:
        return [0, 0]
    image = cv2.imread(str(out_dir / frames[0]["image"]), cv2.IMREAD_UNCHANGED)
    return [int(image.shape[1]), int(image.shape[0])]
