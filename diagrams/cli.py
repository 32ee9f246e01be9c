"""The ``craniodrill`` command line. It only parses arguments and calls ``diagrams``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import craniodrill  # noqa: F401  (pydrake and cv2 before torch)
from craniodrill.diagrams.scenario import ScenarioError, default_scenario_yaml, load_scenario

EXIT_USAGE = 2


def _add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario", metavar="FILE", help="scenario YAML (default: the embedded default)"
    )
    parser.add_argument(
        "--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
        help="override one scenario key, e.g. --set planner.plane_fit=false (repeatable)",
    )


def _make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="craniodrill",
        description="Autonomous cranial-window drilling: simulate, inspect and run the "
        "Drake diagram. Simulated results describe the project's specimen model, not real "
        "eggs or mice.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    simulate = commands.add_parser("simulate", help="run one simulated trial")
    _add_scenario_arguments(simulate)
    simulate.add_argument("--out", metavar="DIR", default="runs/latest",
                          help="output folder for summary.json and logs (default runs/latest)")
    simulate.add_argument("--meshcat", action="store_true",
                          help="show the trial in Drake's Meshcat on localhost (real time)")
    simulate.add_argument("--quiet", action="store_true", help="no progress bar")
    simulate.add_argument("--report", action="store_true",
                          help="also write DIR/report/ (PNGs and index.html) from the log")

    inspect = commands.add_parser("inspect", help="draw the diagram with Graphviz")
    _add_scenario_arguments(inspect)
    inspect.add_argument("--hardware", action="store_true",
                         help="draw the diagram against the hardware (LCM) station")
    inspect.add_argument("--out", metavar="FILE", required=True,
                         help="output file: .svg, .png or .dot")
    inspect.add_argument("--depth", type=int, default=2, help="subsystem depth to draw")

    hardware = commands.add_parser(
        "hardware", help="run a trial on the lab's arm over LCM (real time)")
    _add_scenario_arguments(hardware)
    hardware.add_argument("--lcm-url", metavar="URL", default=None,
                          help="LCM URL (default lcm.url: udpm://239.255.76.67:7667?ttl=0)")
    hardware.add_argument("--dry-run", action="store_true",
                          help="run perception and planner but never command motion: the "
                          "arm holds the posture measured at start-up")
    hardware.add_argument("--out", metavar="DIR", default="runs/hardware",
                          help="output folder for summary.json and the all-channel LCM log")

    sim_driver = commands.add_parser(
        "sim-driver", help="the LCM hardware emulator: simulated arm, specimen, force sensor "
        "and camera behind the lab's channels (real time)")
    _add_scenario_arguments(sim_driver)
    sim_driver.add_argument("--lcm-url", metavar="URL", default=None,
                            help="LCM URL (default lcm.url)")
    sim_driver.add_argument("--out", metavar="DIR", default="runs/sim_driver",
                            help="output folder for the ground-truth summary.json")

    replay = commands.add_parser(
        "replay", help="re-run the controller on a hardware run's LCM log and compare its "
        "completion estimates")
    replay.add_argument("log", metavar="LOG",
                        help="the run's folder (lcm_all.lcm, camera.lcm) or its lcm_all.lcm")
    _add_scenario_arguments(replay)
    replay.add_argument("--truth", metavar="FILE", default=None,
                        help="the emulator's truth.lcm, to hold both runs' estimates against")
    replay.add_argument("--out", metavar="DIR", default="runs/replay",
                        help="output folder for the replay's logs and summary.json")

    report = commands.add_parser(
        "report", help="draw a simulated run's log as PNGs and an HTML page (RUN_DIR/report/)")
    report.add_argument("run", metavar="RUN_DIR",
                        help="a run's folder (signals.lcm and summary.json: simulate, sweep)")

    jog = commands.add_parser(
        "jog", help="jog the drill tip from the keyboard in tool-frame steps (over LCM)")
    _add_scenario_arguments(jog)
    jog.add_argument("--lcm-url", metavar="URL", default=None, help="LCM URL (default lcm.url)")

    commands.add_parser(  # main() hands its arguments to the publisher's own parser
        "force-publisher", add_help=False,
        help="the Raspberry Pi force publisher (see `craniodrill force-publisher --help`)")

    benchmark = commands.add_parser(
        "benchmark", help="speed and accuracy figures as JSON (benchmark.json)"
    )
    _add_scenario_arguments(benchmark)
    benchmark.add_argument("--out", metavar="DIR", default="runs/benchmark",
                           help="output folder (default runs/benchmark)")
    benchmark.add_argument("--only", choices=("trial", "image", "full", "ik", "hardware",
                                              "parallel"),
                           help="run one group only")

    sweep = commands.add_parser(
        "sweep", help="N seeded trials of one specimen kind (sweep.json, one folder a trial)"
    )
    sweep.add_argument("--kind", choices=("egg", "mouse"), default="egg")
    sweep.add_argument("--trials", type=int, default=20)
    sweep.add_argument("--first-seed", type=int, default=0)
    sweep.add_argument("--workers", type=int, default=2, help="parallel trial processes")
    sweep.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append",
                       default=[], help="scenario override applied to every trial")
    sweep.add_argument("--out", metavar="DIR", default="runs/sweep")

    ablation = commands.add_parser(
        "ablation", help="the paper's ablation: image only, + force, + plane fitting, full, "
        "over N seeded specimens (ablation.json/.md/.csv/.png)")
    ablation.add_argument("--kind", choices=("egg", "mouse"), default="egg")
    ablation.add_argument("--trials", type=int, default=20, help="specimens a setting")
    ablation.add_argument("--first-seed", type=int, default=0)
    ablation.add_argument("--settings", nargs="+", metavar="NAME",
                          help="image_only image_force image_plane full (default: all four "
                          "for eggs, full for mice)")
    ablation.add_argument("--workers", type=int, default=2, help="local trial processes")
    ablation.add_argument("--resume", action="store_true",
                          help="read the trials already in --out (summary.json) instead of "
                          "running them again: an interrupted run, or more --trials")
    ablation.add_argument("--executor", metavar="ADDR", default=None,
                          help="a dask.distributed scheduler, e.g. tcp://host:8786 (default: "
                          "the local process pool)")
    ablation.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append",
                          default=[], help="scenario override applied to every trial")
    ablation.add_argument("--out", metavar="DIR", default="runs/ablation")

    dataset = commands.add_parser(
        "dataset", help="record a training dataset from simulated trials"
    )
    dataset_kinds = dataset.add_subparsers(dest="dataset", metavar="WHAT", required=True)
    image = dataset_kinds.add_parser(
        "image", help="camera frames and 6-class masks (index.json, frames/, masks/)"
    )
    image.add_argument("--kind", choices=("egg", "mouse"), required=True)
    image.add_argument("--trials", type=int, required=True, help="seeded trials to record")
    image.add_argument("--out", metavar="DIR", required=True)
    image.add_argument("--first-seed", type=int, default=1000)
    image.add_argument("--frame-period", type=float, default=4.0,
                       help="simulated seconds between kept frames (default 4)")
    image.add_argument("--max-time", type=float, default=400.0,
                       help="longest trial, simulated seconds (default 400)")
    image.add_argument("--workers", type=int, default=2, help="parallel trial processes")
    image.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append",
                       default=[], help="scenario override applied to every trial")
    merge = dataset_kinds.add_parser(
        "merge", help="one image dataset of several recorded ones (an index.json whose "
        "paths point into them; splits kept)"
    )
    merge.add_argument("sources", metavar="SRC", nargs="+", help="recorded dataset folders")
    merge.add_argument("--out", metavar="DIR", required=True)
    merge.set_defaults(overrides=[])
    force = dataset_kinds.add_parser(
        "force", help="20 Hz force, tip motion and completion at the drill (index.json, "
        "trials/)"
    )
    force.add_argument("--kind", choices=("egg", "mouse"), required=True)
    force.add_argument("--trials", type=int, required=True, help="seeded trials to record")
    force.add_argument("--out", metavar="DIR", required=True)
    force.add_argument("--first-seed", type=int, default=2000)
    force.add_argument("--mode", choices=("image", "oracle"), default="image",
                       help="completion estimate driving the loop (default image: the "
                       "paper's image-only trials)")
    force.add_argument("--max-time", type=float, default=600.0,
                       help="longest trial, simulated seconds (default 600)")
    force.add_argument("--workers", type=int, default=2, help="parallel trial processes")
    force.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append",
                       default=[], help="scenario override applied to every trial")
    force.add_argument("--vary-speed", type=float, nargs=2, metavar=("LO", "HI"),
                       default=None, help="draw each trial's descent speed -planner.v_z "
                       "uniformly in [LO, HI] um/s, so the feed at a given completion "
                       "differs between trials")
    force.add_argument("--vary-exponent", type=float, nargs=2, metavar=("LO", "HI"),
                       default=None, help="--mode oracle: draw each trial's "
                       "perception.oracle_exponent log-uniformly in [LO, HI]")

    train = commands.add_parser("train", help="train a perception network (CPU, seeded)")
    train_kinds = train.add_subparsers(dest="network", metavar="WHAT", required=True)
    train_image = train_kinds.add_parser("image", help="the image network (box + map)")
    train_image.add_argument("--kind", choices=("egg", "mouse"), required=True)
    train_image.add_argument("--data", metavar="DIR", default=None,
                             help="dataset folder (default runs/dataset_image_<kind>)")
    train_image.add_argument("--out", metavar="FILE", default=None,
                             help="checkpoint (default models/image_net_<kind>.pt)")
    train_image.add_argument("--steps", type=int, default=8000,
                             help="optimiser steps (default 8000, as both shipped networks)")
    train_image.add_argument("--seed", type=int, default=0)
    train_image.add_argument("--time-limit", type=float, default=1680.0,
                             help="stop training after this many seconds (default 28 min)")
    train_image.add_argument("--set", dest="overrides", metavar="SECTION.KEY=VALUE",
                             action="append", default=[],
                             help="override one key of the network (net.), annotation "
                             "(annotation.) or training (train.) configuration, e.g. "
                             "--set net.crop_margin=0.2 (repeatable; stored in the checkpoint)")

    train_force = train_kinds.add_parser("force", help="the force LSTM (320x7 -> 80)")
    _add_force_lstm_arguments(train_force, weights_flag="--out")
    train_force.add_argument("--steps", type=int, default=4000)
    train_force.add_argument("--seed", type=int, default=0)
    train_force.add_argument("--top-weight", type=float, default=0.0,
                             help="loss weight 1 + W * target: stress high completion")
    train_force.add_argument("--time-limit", type=float, default=1500.0,
                             help="stop training after this many seconds (default 25 min)")
    train_force.add_argument("--height-jitter", type=float, default=None, metavar="M",
                             help="largest std of the tip-height noise added to training "
                             "windows, m (default ForceTrainingConfig's, 5e-6; 0: none)")
    train_force.add_argument("--ignore-input", dest="ignored_inputs", action="append",
                             default=[], metavar="CHANNEL",
                             choices=("force_x", "force_y", "force_z", "x", "y", "z", "v_z"),
                             help="an input channel the network does not see (repeatable)")
    train_force.add_argument("--ema-decay", type=float, default=0.0, metavar="D",
                             help="per-step decay of a moving average of the weights, which "
                             "is validated and saved (0, the default: off)")
    train_force.add_argument("--bf16", action="store_true",
                             help="forward pass under bf16 autocast (the weights stay float32)")

    calibrate = commands.add_parser(
        "calibrate", help="fit a checkpoint's progress-bar calibration (val split or trials)"
    )
    calibrate_kinds = calibrate.add_subparsers(dest="network", metavar="WHAT", required=True)
    calibrate_image = calibrate_kinds.add_parser(
        "image", help="reading -> completion table (perception.bar_calibration), in place"
    )
    _add_image_net_arguments(calibrate_image)
    calibrate_image.add_argument(
        "--truth", choices=("quarters", "continuous"), default="quarters",
        help="quarters: the dataset's val masks; continuous: the specimen's truth on "
        "oracle trials with the camera on (diagrams/calibration.py)")
    calibrate_image.add_argument("--trials", type=int, default=4,
                                 help="continuous: oracle trials (seeds 3000+)")
    calibrate_image.add_argument("--first-seed", type=int, default=3000)
    calibrate_image.add_argument("--frame-period", type=float, default=2.0,
                                 help="continuous: seconds between sampled frames")
    calibrate_image.add_argument("--workers", type=int, default=2)
    calibrate_image.add_argument("--set", dest="overrides", metavar="KEY=VALUE",
                                 action="append", default=[],
                                 help="continuous: scenario override for every trial")

    evaluate = commands.add_parser("evaluate", help="evaluate a perception network")
    evaluate_kinds = evaluate.add_subparsers(dest="network", metavar="WHAT", required=True)
    evaluate_image = evaluate_kinds.add_parser(
        "image", help="MAPE (blurred too), mAP and FPS on held-out frames (image_eval.json)"
    )
    _add_image_net_arguments(evaluate_image)
    evaluate_image.add_argument("--split", default="test", choices=("train", "val", "test"))
    evaluate_image.add_argument("--out", metavar="DIR", required=True)

    evaluate_force = evaluate_kinds.add_parser(
        "force", help="acc(dt) curve, its line fit (stored in the weights) and LSTM time "
        "(force_eval.json, force_accuracy.png)"
    )
    _add_force_lstm_arguments(evaluate_force, weights_flag="--weights")
    evaluate_force.add_argument("--split", default="test", choices=("train", "val", "test"))
    evaluate_force.add_argument("--out", metavar="DIR", required=True)
    evaluate_force.add_argument(
        "--write-fit", action="store_true",
        help="store the line fit in the weights even when --data is not the dataset they "
        "were trained on (by default it is stored only for that dataset)")

    evaluate_perception = evaluate_kinds.add_parser(
        "perception", help="the paper's Table II: image only vs image + force, MAPE at each "
        "blur level and FPS, on held-out closed-loop trials (perception_eval.json, .md)"
    )
    evaluate_perception.add_argument("--kind", choices=("egg", "mouse"), required=True)
    evaluate_perception.add_argument("--trials", type=int, default=2,
                                     help="held-out trials per blur level")
    evaluate_perception.add_argument("--first-seed", type=int, default=9000)
    evaluate_perception.add_argument("--kernels", type=int, nargs="+", default=[0, 3, 5, 7],
                                     help="Gaussian blur kernels (0: the original frames)")
    evaluate_perception.add_argument("--workers", type=int, default=2,
                                     help="parallel trial processes")
    evaluate_perception.add_argument("--set", dest="overrides", metavar="KEY=VALUE",
                                     action="append", default=[],
                                     help="scenario override applied to every trial")
    evaluate_perception.add_argument("--out", metavar="DIR", required=True)

    scenario = commands.add_parser("scenario", help="print the embedded default scenario")
    scenario.add_argument("--check", metavar="FILE",
                          help="validate FILE instead and print the merged scenario")
    return parser


def _add_image_net_arguments(parser: argparse.ArgumentParser) -> None:
    """--kind, --data and --weights of the commands that read a trained image network."""
    parser.add_argument("--kind", choices=("egg", "mouse"), required=True)
    parser.add_argument("--data", metavar="DIR", default=None,
                        help="dataset folder (default runs/dataset_image_<kind>)")
    parser.add_argument("--weights", metavar="FILE", default=None,
                        help="checkpoint (default models/image_net_<kind>.pt)")


def _add_force_lstm_arguments(parser: argparse.ArgumentParser, weights_flag: str) -> None:
    """--kind, --data and the checkpoint of the commands that train or read a force LSTM."""
    parser.add_argument("--kind", choices=("egg", "mouse"), required=True)
    parser.add_argument("--data", metavar="DIR", nargs="+", default=None,
                        help="dataset folder(s), splits pooled by name (default "
                        "runs/dataset_force_<kind>)")
    parser.add_argument(weights_flag, dest="weights", metavar="FILE", default=None,
                        help="checkpoint (default models/force_lstm_<kind>.pt)")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["force-publisher"]:  # its own parser (the Pi runs it without this CLI)
        from craniodrill.hardware.force_publisher import main as publisher_main

        return publisher_main(argv[1:])
    args = _make_parser().parse_args(argv)
    args.argv = argv  # the command as given, for the model cards' reproduce lines
    try:
        return _COMMANDS[args.command](args)
    except ScenarioError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE


def _simulate(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.trial import run_trial

    scenario = load_scenario(args.scenario, args.overrides)
    if args.quiet:
        scenario.simulation.progress = False
    meshcat = None
    if args.meshcat:
        from pydrake.geometry import Meshcat, MeshcatParams

        meshcat = Meshcat(MeshcatParams(host="localhost"))
        print(f"craniodrill: Meshcat at {meshcat.web_url()}", file=sys.stderr)
    summary = run_trial(scenario, out_dir=Path(args.out), meshcat=meshcat)
    print(json.dumps(summary, indent=2))
    if args.report:
        if not scenario.simulation.log_lcm:
            print("craniodrill: --report needs the signal log (simulation.log_lcm: true)",
                  file=sys.stderr)
            return 1
        return _report(argparse.Namespace(run=args.out))
    return 0


def _report(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.report import ReportError, write_trial_report

    try:
        paths = write_trial_report(Path(args.run))
    except ReportError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return 1
    print(f"craniodrill: report at {paths[-1]}", file=sys.stderr)
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.graphviz import DrawError, draw_diagram
    from craniodrill.diagrams.trial import build_trial

    scenario = load_scenario(args.scenario, args.overrides)
    scenario.perception.image_worker = False  # drawn, not run: no worker process
    trial = build_trial(scenario, hardware=args.hardware)
    try:
        path = draw_diagram(trial.diagram, Path(args.out), max_depth=args.depth)
    except DrawError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE
    print(path)
    return 0


def _hardware(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.hardware_trial import HardwareError, run_hardware
    from craniodrill.hardware.video_capture import CaptureError

    scenario = load_scenario(args.scenario, args.overrides)
    try:
        summary = run_hardware(scenario, args.lcm_url, dry_run=args.dry_run,
                               out_dir=Path(args.out))
    except (HardwareError, CaptureError) as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from craniodrill.hardware.replay import SCENARIO_FILE, ReplayError, replay_run

    run_dir = Path(args.log)
    if run_dir.is_file():
        run_dir = run_dir.parent
    # The run's own scenario (`hardware --out` saves it) unless one is given.
    recorded = run_dir / SCENARIO_FILE
    scenario_file = args.scenario or (str(recorded) if recorded.is_file() else None)
    scenario = load_scenario(scenario_file, args.overrides)
    try:
        summary = replay_run(scenario, run_dir, Path(args.out),
                             Path(args.truth) if args.truth else None)
    except ReplayError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2))
    return 0


def _sim_driver(args: argparse.Namespace) -> int:
    from craniodrill.hardware.emulator import run_emulator

    scenario = load_scenario(args.scenario, args.overrides)
    print(json.dumps(run_emulator(scenario, args.lcm_url, Path(args.out)), indent=2))
    return 0


def _jog(args: argparse.Namespace) -> int:
    from pydrake.lcm import DrakeLcm

    from craniodrill.diagrams.hardware_trial import HardwareError
    from craniodrill.hardware.jog import run_jog

    scenario = load_scenario(args.scenario, args.overrides)
    try:
        return run_jog(scenario, DrakeLcm(args.lcm_url or scenario.lcm.url))
    except HardwareError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return 1


def _benchmark(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.benchmark import run_benchmark

    scenario = load_scenario(args.scenario, args.overrides)
    print(json.dumps(run_benchmark(scenario, Path(args.out), args.only), indent=2))
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.sweep import run_sweep

    load_scenario(overrides=args.overrides)  # one-line errors before any process starts
    report = run_sweep(args.kind, args.trials, args.overrides, args.workers, Path(args.out),
                       args.first_seed)
    print(json.dumps(report["summary"], indent=2))
    return 0


def _ablation(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.ablation import SETTINGS, run_ablation

    load_scenario(overrides=args.overrides)  # one-line errors before any process starts
    unknown = [name for name in args.settings or () if name not in SETTINGS]
    if unknown:
        print(f"craniodrill: --settings: unknown {unknown}; the settings are "
              f"{list(SETTINGS)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        report = run_ablation(args.kind, args.trials, Path(args.out), args.settings,
                              args.workers, args.executor, args.first_seed, args.overrides,
                              resume=args.resume)
    except ValueError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return 1
    print(json.dumps({name: {key: row[key] for key in (
        "n", "success_rate", "under_drill_rate", "over_drill_model_rate",
        "over_drill_intervened_rate", "mean_time_min", "time_p_value_vs_baseline")}
        for name, row in report["settings"].items()}, indent=2))
    return 0


def _dataset(args: argparse.Namespace) -> int:
    load_scenario(overrides=args.overrides)  # one-line errors before any process starts
    if args.dataset == "force":
        return _dataset_force(args)
    from craniodrill.diagrams.dataset import merge_image_datasets, record_image_dataset

    try:
        if args.dataset == "merge":
            index = merge_image_datasets(args.sources, args.out)
        else:
            index = record_image_dataset(
                args.kind, args.trials, Path(args.out), first_seed=args.first_seed,
                frame_period_s=args.frame_period, max_time_s=args.max_time,
                workers=args.workers, overrides=args.overrides,
            )
    except ValueError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps({"out": str(args.out), "frames": len(index["frames"]),
                      "counts": index["counts"]}, indent=2))
    return 0


def _dataset_force(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.force_dataset import record_force_dataset

    try:
        index = record_force_dataset(
            args.kind, args.trials, Path(args.out), first_seed=args.first_seed, mode=args.mode,
            max_time_s=args.max_time, workers=args.workers, overrides=tuple(args.overrides),
            vary_v_z=None if args.vary_speed is None
            else tuple(-1e-6 * speed for speed in args.vary_speed),
            vary_exponent=args.vary_exponent,
        )
    except ValueError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps({"out": str(args.out), "rows": index["rows"], "counts": index["counts"],
                      "outcomes": [entry["outcome"] for entry in index["trials"]]}, indent=2))
    return 0


_NETWORK_FILES = {"image": ("dataset_image", "image_net"), "force": ("dataset_force", "force_lstm")}


def _network_paths(
    args: argparse.Namespace, network: str, weights: str | None
) -> tuple[Path | list[Path], Path]:
    """The dataset folder (``--data`` or ``runs/<dataset>_<kind>``) and the checkpoint
    (``weights`` or ``models/<network>_<kind>.pt``) of an ``image`` or ``force`` command;
    ``force`` takes one or more folders, so its data is a list."""
    from craniodrill.models import MODELS_DIR

    dataset, checkpoint = _NETWORK_FILES[network]
    default = f"runs/{dataset}_{args.kind}"
    if network == "force":
        data: Path | list[Path] = [Path(folder) for folder in (args.data or [default])]
    else:
        data = Path(args.data or default)
    return data, Path(weights or MODELS_DIR / f"{checkpoint}_{args.kind}.pt")


def _report_missing(*paths: Path) -> bool:
    """Prints a one-line error for the first of ``paths`` that is not a file; True then."""
    for path in paths:
        if not path.is_file():
            print(f"craniodrill: {path}: not found", file=sys.stderr)
            return True
    return False


def _no_dataset(data: Path, network: str, kind: str) -> bool:
    """Prints how to record the dataset when ``data`` has none; True then."""
    if (data / "index.json").is_file():
        return False
    print(f"craniodrill: {data / 'index.json'}: no dataset (record one with "
          f"`craniodrill dataset {network} --kind {kind} --out {data}`)", file=sys.stderr)
    return True


def _update_model_card(
    weights: Path, updates: dict, command_prefix: str, argv: list[str]
) -> None:
    """Merges ``updates`` into the model card beside ``weights`` (if there is one) and
    replaces its ``reproduce`` line starting with ``command_prefix`` by ``craniodrill argv``."""
    card = weights.with_suffix(".json")
    if not card.is_file():
        return
    content = {**json.loads(card.read_text()), **updates}
    command = " ".join(["craniodrill", *argv])
    content["reproduce"] = [c for c in content.get("reproduce", [])
                            if not c.startswith(command_prefix)] + [command]
    card.write_text(json.dumps(content, indent=1, default=str) + "\n")


def _train(args: argparse.Namespace) -> int:
    if args.network == "force":
        return _train_force(args)
    data, out = _network_paths(args, "image", args.out)
    if _no_dataset(data, "image", args.kind):
        return EXIT_USAGE
    from craniodrill.perception.image_training import apply_config_overrides, train_image_net

    try:
        net_config, annotation_config, train_config = apply_config_overrides(args.overrides)
    except ValueError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE
    metadata = train_image_net(data, out, steps=args.steps, seed=args.seed,
                               time_limit_s=args.time_limit, net_config=net_config,
                               annotation_config=annotation_config, train_config=train_config)
    metadata["command_line"] = [sys.argv[0], *args.argv]  # as given, also in-process
    from craniodrill.perception.image_training import calibrate_checkpoint

    metadata["bar_calibration"] = calibrate_checkpoint(out, data)
    card = write_model_card(out, metadata, data)
    print(json.dumps({"out": str(out), "card": str(card),
                      "val_metrics": metadata.get("val_metrics"),
                      "wall_time_s": metadata.get("wall_time_s")}, indent=2, default=str))
    return 0


def _force_training_config(args: argparse.Namespace):
    from craniodrill.perception.force_lstm import ForceTrainingConfig

    # A bad --ema-decay raises ValueError, which _train_force reports in one line.
    config = ForceTrainingConfig(top_weight=args.top_weight, ema_decay=args.ema_decay,
                                 autocast_bf16=args.bf16)
    if args.height_jitter is not None:
        config = dataclasses.replace(config, height_jitter_m=args.height_jitter)
    return config


def _train_force(args: argparse.Namespace) -> int:
    data, out = _network_paths(args, "force", args.weights)
    if any(_no_dataset(folder, "force", args.kind) for folder in data):
        return EXIT_USAGE
    for folder in data:
        index = json.loads((folder / "index.json").read_text())
        if index.get("complete") is False:
            wanted = index.get("recorded_with", {}).get("trials", "?")
            print(f"craniodrill: warning: {folder / 'index.json'}: {len(index['trials'])} of "
                  f"{wanted} trials recorded (an interrupted recording; the same `dataset "
                  f"force` command finishes it)", file=sys.stderr)
    from craniodrill.perception.force_lstm import (
        ForceLstmConfig,
        accuracy_curve,
        load_force_lstm,
        train_force_lstm,
        write_accuracy_fit,
    )

    try:
        metadata = train_force_lstm(data, out, steps=args.steps, seed=args.seed,
                                    time_limit_s=args.time_limit,
                                    config=ForceLstmConfig(
                                        ignored_inputs=tuple(args.ignored_inputs)),
                                    train_config=_force_training_config(args))
        # A first fit of acc(dt) on the val split, so the weights work in fusion at once;
        # `evaluate force` replaces it with the held-out test split's.
        fit = accuracy_curve(load_force_lstm(out), data, split="val")
    except ValueError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE
    write_accuracy_fit(out, fit["a"], fit["b"], split="val")
    metadata["acc_fit"] = {"a": fit["a"], "b": fit["b"], "split": "val"}
    card = write_model_card(out, metadata, data,
                            [_dataset_command(folder, "force") for folder in data])
    print(json.dumps({"out": str(out), "card": str(card), "val_metrics": metadata["val_metrics"],
                      "acc_fit_val": metadata["acc_fit"],
                      "wall_time_s": metadata["wall_time_s"]}, indent=2, default=str))
    return 0


def _dataset_command(data: Path, what: str, out: str | None = None) -> str | None:
    """The ``craniodrill dataset <what>`` command that recorded ``data``, from its index's
    ``recorded_with`` (None for a dataset without it); for a merged one, the commands
    that recorded its sources and the merge, joined by ``&&``."""
    index = json.loads((data / "index.json").read_text())
    if index.get("merged_from"):
        sources = index["merged_from"]
        # Each source read where it lies from this folder, named as the merge was given it.
        recorded = [_dataset_command(data / source["path"], what, source["dir"])
                    for source in sources]
        merge = " ".join(["craniodrill dataset merge", *(source["dir"] for source in sources),
                          "--out", str(out if out is not None else data)])
        return " && ".join([command for command in recorded if command] + [merge])
    recorded = index.get("recorded_with")
    if not recorded:
        return None
    flags = [("--kind", index["kind"]), ("--trials", recorded["trials"]),
             ("--first-seed", recorded["first_seed"])]
    if what == "image":
        flags.append(("--frame-period", recorded["frame_period_s"]))
    else:
        flags.append(("--mode", recorded["mode"]))
    flags += [("--max-time", recorded["max_time_s"]), ("--out", out if out is not None else data)]
    flags += [("--set", override) for override in recorded.get("overrides", [])]
    if "vary_v_z" in recorded:
        flags.append(("--vary-speed", " ".join(f"{-1e6 * v:g}" for v in recorded["vary_v_z"])))
    if "vary_exponent" in recorded:
        flags.append(("--vary-exponent", " ".join(f"{e:g}" for e in recorded["vary_exponent"])))
    return " ".join([f"craniodrill dataset {what}", *(f"{flag} {value}" for flag, value in flags)])


def write_model_card(
    weights: Path, metadata: dict, data: Path | list[Path],
    dataset_commands: list[str | None] | None = None,
) -> Path:
    """``<weights>.json`` beside the checkpoint: its metadata (less the loss history) and
    the commands that reproduce it (recording each dataset folder, then training),
    readable without torch."""
    folders = data if isinstance(data, list) else [data]
    counts: dict[str, int] = {}
    for folder in folders:
        for split, count in json.loads((folder / "index.json").read_text()).get(
                "counts", {}).items():
            counts[split] = counts.get(split, 0) + count
    if dataset_commands is None:
        dataset_commands = [_dataset_command(folder, "image") for folder in folders]
    card = {
        **{key: value for key, value in metadata.items() if key != "history"},
        "final_losses": metadata["history"][-1] if metadata.get("history") else None,
        "dataset_counts": counts,
        "reproduce": [command for command in (*dataset_commands, " ".join(
            ["craniodrill", *metadata["command_line"][1:]])) if command],
        "note": "trained on simulated data of the project's specimen, sensor and camera "
                "models",
    }
    path = weights.with_suffix(".json")
    path.write_text(json.dumps(card, indent=1, default=str) + "\n")
    return path


def _calibrate(args: argparse.Namespace) -> int:
    data, weights = _network_paths(args, "image", args.weights)
    if args.truth == "continuous":
        if _report_missing(weights):
            return EXIT_USAGE
        from craniodrill.diagrams.calibration import calibrate_on_trials

        try:
            table = calibrate_on_trials(weights, args.kind, trials=args.trials,
                                        first_seed=args.first_seed,
                                        frame_period_s=args.frame_period, workers=args.workers,
                                        overrides=tuple(args.overrides))
        except ValueError as error:
            print(f"craniodrill: {error}", file=sys.stderr)
            return EXIT_USAGE
        _update_model_card(weights, {"bar_calibration": table}, "craniodrill calibrate",
                           args.argv)
        print(json.dumps({"weights": str(weights), **table}, indent=1))
        return 0
    if _report_missing(data / "index.json", weights):
        return EXIT_USAGE
    from craniodrill.perception.image_training import calibrate_checkpoint

    table = calibrate_checkpoint(weights, data)
    # Keep the model card in step with the checkpoint.
    _update_model_card(weights, {"bar_calibration": table}, "craniodrill calibrate",
                           args.argv)
    print(json.dumps({"weights": str(weights), **table}, indent=1))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    if args.network == "force":
        return _evaluate_force(args)
    if args.network == "perception":
        return _evaluate_perception(args)
    data, weights = _network_paths(args, "image", args.weights)
    if _report_missing(data / "index.json", weights):
        return EXIT_USAGE
    from craniodrill.perception.image_metrics import evaluate
    from craniodrill.perception.image_training import load_image_net

    model = load_image_net(weights)
    result = {"kind": args.kind, **evaluate(model, data, split=args.split, progress=True),
              "weights": str(weights), "dataset": str(data), "split": args.split,
              "note": "simulated: held-out frames of the project's specimen and camera models"}
    # The test figures of the weights' own recording go into the model card, where the
    # benchmark's table reads them (an evaluation on another recording does not).
    from craniodrill.perception.image_training import dataset_hash

    if args.split == "test" and dataset_hash(data) == model.metadata.get("dataset_hash"):
        _update_model_card(weights, {"image_eval": {key: result[key] for key in (
            "mape", "mape_drilled_ring", "map", "ap50", "ap75", "fps", "n_frames")}},
            "craniodrill evaluate image", args.argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "image_eval.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


def _evaluate_force(args: argparse.Namespace) -> int:
    data, weights = _network_paths(args, "force", args.weights)
    if _report_missing(*(folder / "index.json" for folder in data), weights):
        return EXIT_USAGE
    from craniodrill.perception.force_lstm import (
        dataset_hash,
        evaluate_force,
        load_force_lstm,
        plot_accuracy_curve,
        write_accuracy_fit,
    )

    try:
        model = load_force_lstm(weights)
        result = evaluate_force(model, data, split=args.split)
    except ValueError as error:
        print(f"craniodrill: {error}", file=sys.stderr)
        return EXIT_USAGE
    # The fit fusion reads (w2 = acc(dt) / 100) comes from this evaluation, never the
    # paper's constants. It is stored only for the weights' own dataset: an evaluation on
    # another one (a new recording, the other kind's) would silently change the fusion
    # weights of the shipped model.
    own_dataset = dataset_hash(data) == model.metadata.get("dataset_hash")
    result["acc_fit_written"] = own_dataset or args.write_fit
    if result["acc_fit_written"]:
        write_accuracy_fit(weights, result["a"], result["b"], split=args.split,
                           blind_level=result["force_blind_level"])
        _update_model_card(weights, {
            "acc_fit": {"a": result["a"], "b": result["b"], "split": args.split},
            "force_blind_level": result["force_blind_level"],
            "force_eval": {key: result[key] for key in
                           ("acc_at_0", "a", "b", "n_windows", "lstm_ms_median", "split",
                            "over_read_percent")},
        }, "craniodrill evaluate force", args.argv)
    else:
        print(f"craniodrill: note: {weights}: trained on another dataset than "
              f"{', '.join(str(folder) for folder in data)}; its acc_fit (fusion's w2) is "
              "left as it is (--write-fit stores this one)", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"kind": args.kind, **result, "weights": str(weights),
              "dataset": [str(folder) for folder in data] if len(data) > 1 else str(data[0]),
              "note": "simulated: held-out trials of the project's specimen and sensor models"}
    (out / "force_eval.json").write_text(json.dumps(result, indent=2) + "\n")
    plot_accuracy_curve(result, out / "force_accuracy.png",
                        title=f"force LSTM ({args.kind}, {args.split}): "
                        f"acc(0) = {result['acc_at_0']:.1f} %")
    print(json.dumps({key: value for key, value in result.items() if key not in
                      ("acc_curve", "dt_s")}, indent=2))
    return 0


def _evaluate_perception(args: argparse.Namespace) -> int:
    from craniodrill.diagrams.controller import (
        force_weights_path,
        image_weights_path,
        load_force_network,
    )
    from craniodrill.diagrams.perception_eval import evaluate_perception

    # One-line errors (a bad key, a missing network) before any trial process starts.
    scenario = load_scenario(overrides=[f"specimen.kind={args.kind}", *args.overrides])
    if _report_missing(image_weights_path(scenario), force_weights_path(scenario)):
        return EXIT_USAGE
    lstm_hz = load_force_network(scenario).config.rate_hz
    report = evaluate_perception(
        args.kind, Path(args.out), trials=args.trials, first_seed=args.first_seed,
        kernels=args.kernels, overrides=args.overrides, workers=args.workers,
        lstm_ticks_per_frame=lstm_hz / scenario.perception.camera.rate_hz,
    )
    print((Path(args.out) / "perception_eval.md").read_text(), end="")
    print(json.dumps({key: report[key] for key in ("kind", "image_only", "image_force",
                                                   "fusion_lowers_mape_everywhere")}, indent=2))
    return 0


def _scenario(args: argparse.Namespace) -> int:
    if args.check is None:
        print(default_scenario_yaml(), end="")
        return 0
    from pydrake.common.yaml import yaml_dump_typed

    print(yaml_dump_typed(load_scenario(args.check)), end="")
    return 0


_COMMANDS = {
    "simulate": _simulate,
    "inspect": _inspect,
    "hardware": _hardware,
    "sim-driver": _sim_driver,
    "replay": _replay,
    "report": _report,
    "jog": _jog,
    "benchmark": _benchmark,
    "sweep": _sweep,
    "ablation": _ablation,
    "dataset": _dataset,
    "train": _train,
    "calibrate": _calibrate,
    "evaluate": _evaluate,
    "scenario": _scenario,
}

if __name__ == "__main__":
    sys.exit(main())
