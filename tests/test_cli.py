"""The command line: help, inspect draws the diagram, simulate writes a summary."""

import json
import subprocess
import sys

import pytest

CLI = [sys.executable, "-m", "craniodrill.diagrams.cli"]


def _run(*args, check=True):
    return subprocess.run([*CLI, *args], capture_output=True, text=True, check=check)


def test_help_lists_the_commands():
    out = _run("--help").stdout
    for command in ("simulate", "inspect", "scenario", "sweep", "benchmark", "dataset", "train",
                    "evaluate", "hardware", "sim-driver", "jog", "force-publisher"):
        assert command in out


def test_hardware_without_a_robot_driver_says_which_channel(tmp_path):
    result = _run("hardware", "--lcm-url", "memq://", "--set", "perception.mode=image",
                  "--set", "hardware.startup_timeout_s=0.3", "--out", str(tmp_path), check=False)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1] == (
        "craniodrill: ARM8_STATUS: no arm status within 0.3 s on memq:// (is the robot driver "
        "or `craniodrill sim-driver` running, with the same URL?)")


def test_hardware_rejects_oracle_perception_in_one_line(tmp_path):
    result = _run("hardware", "--lcm-url", "memq://", "--set", "perception.mode=oracle",
                  "--out", str(tmp_path), check=False)
    assert result.returncode == 2
    assert result.stderr.strip() == (
        "craniodrill: perception.mode: oracle reads the specimen's ground truth, which the lab "
        "does not have; use image or image_force")


@pytest.mark.parametrize("hardware", [False, True], ids=["sim", "hardware"])
def test_inspect_writes_an_svg_with_the_design_names(tmp_path, hardware):
    out = tmp_path / "diagram.svg"
    _run("inspect", "--out", str(out), *(["--hardware"] if hardware else []))
    svg = out.read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    for name in ("station", "arm.position_commanded", "arm.position_measured", "arm.tool_pose"):
        assert name in svg
    # The full closed loop, every block under its DESIGN.md name, against either station.
    blocks = ["image_completion", "fusion", "plane_fit", "z_planner", "spline", "ik",
              "supervisor", "force_sensor"]
    if hardware:  # the lab's LCM side, with Drake's command sender
        assert "IiwaCommandSender" in svg and "force_sensor.force" in svg
        blocks += ["arm.status_receiver", "input_monitor", "arm.command_gate", "drill_status",
                   "drill_stop"]
    else:
        blocks += ["specimen", "observer"]
    for name in blocks:
        assert f"name={name}<" in svg or f"name={name}" in svg, name


def test_inspect_rejects_an_unknown_format(tmp_path):
    result = _run("inspect", "--out", str(tmp_path / "d.jpg"), check=False)
    assert result.returncode == 2 and "must end in .svg, .png or .dot" in result.stderr


def test_simulate_writes_summary_json_and_log(tmp_path):
    result = _run("simulate", "--quiet", "--set", "simulation.max_time_s=0.5",
                  "--out", str(tmp_path))
    assert (tmp_path / "signals.lcm").stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == json.loads(result.stdout)
    for key in ("outcome", "success", "drilling_time_s", "wall_time_s", "realtime_factor",
                "cut_through_fraction", "max_membrane_depth_um", "specimen", "perception_mode"):
        assert key in summary
    assert summary["specimen"] == "egg"


def test_perception_commands_name_what_is_missing(tmp_path):
    """train / evaluate without a dataset, and image mode without weights: one line that
    names the file, exit code 2."""
    for args in (
        ("train", "image", "--kind", "egg", "--data", str(tmp_path / "none")),
        ("evaluate", "image", "--kind", "mouse", "--data", str(tmp_path / "none"),
         "--out", str(tmp_path / "eval")),
        ("simulate", "--set", "perception.mode=image", "--set",
         f"perception.image_weights={tmp_path / 'missing.pt'}", "--out", str(tmp_path / "s")),
    ):
        result = _run(*args, check=False)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and str(tmp_path) in lines[0], result.stderr


def _tiny_force_dataset(root, seed: int, recorded_with: dict | None = None):
    """Three 420-row random trials (train, val, test): enough for one 320 + 80 window."""
    import numpy as np

    from craniodrill.perception.force_lstm import CHANNELS

    (root / "trials").mkdir(parents=True)
    rng = np.random.default_rng(seed)
    entries = []
    for t, split in enumerate(("train", "val", "test")):
        table = rng.normal(size=(420, 8))
        table[:, 7] = np.clip(np.linspace(0.0, 1.0, 420) + 0.01 * table[:, 7], 0.0, 1.0)
        np.save(root / f"trials/t{t:04d}.npy", table)
        entries.append({"file": f"trials/t{t:04d}.npy", "trial": t, "seed": seed + t,
                        "split": split, "rows": 420})
    index = {"kind": "egg", "rate_hz": 20.0, "channels": list(CHANNELS), "trials": entries,
             "counts": {"train": 1, "val": 1, "test": 1}}
    if recorded_with:
        index["recorded_with"] = recorded_with
    (root / "index.json").write_text(json.dumps(index))
    return root


def test_train_and_evaluate_force_on_two_dataset_folders(tmp_path):
    first = _tiny_force_dataset(tmp_path / "a", 0, {
        "trials": 3, "first_seed": 0, "mode": "image", "max_time_s": 600.0,
        "overrides": ["planner.stop_level=0.95"]})
    second = _tiny_force_dataset(tmp_path / "b", 100)
    index = json.loads((second / "index.json").read_text())
    (second / "index.json").write_text(json.dumps({
        **index, "complete": False, "recorded_with": {
            "trials": 5, "first_seed": 100, "mode": "image", "max_time_s": 600.0,
            "overrides": []}}))
    weights = tmp_path / "lstm.pt"
    trained = _run("train", "force", "--kind", "egg", "--data", str(first), str(second),
                   "--out", str(weights), "--steps", "2")
    # An interrupted recording is used, with a one-line warning that names it.
    warnings = [line for line in trained.stderr.splitlines() if "warning" in line]
    assert warnings == [f"craniodrill: warning: {second / 'index.json'}: 3 of 5 trials "
                        "recorded (an interrupted recording; the same `dataset force` "
                        "command finishes it)"]
    card = json.loads(weights.with_suffix(".json").read_text())
    assert card["dataset_counts"] == {"train": 2, "val": 2, "test": 2}
    assert card["dataset_dir"] == [str(first), str(second)]
    assert card["reproduce"][0] == (
        f"craniodrill dataset force --kind egg --trials 3 --first-seed 0 --mode image "
        f"--max-time 600.0 --out {first} --set planner.stop_level=0.95")
    assert card["reproduce"][1].startswith("craniodrill dataset force --kind egg --trials 5")
    assert card["reproduce"][2].startswith("craniodrill train force --kind egg --data")
    result = _run("evaluate", "force", "--kind", "egg", "--data", str(first), str(second),
                  "--weights", str(weights), "--out", str(tmp_path / "eval"))
    evaluation = json.loads((tmp_path / "eval" / "force_eval.json").read_text())
    assert evaluation["n_windows"] == 2 * 21 and evaluation["dataset"] == [str(first),
                                                                          str(second)]
    assert "acc_at_0" in result.stdout
    missing = _run("evaluate", "force", "--kind", "egg", "--data", str(first),
                   str(tmp_path / "none"), "--out", str(tmp_path / "e2"), "--weights",
                   str(weights), check=False)
    assert missing.returncode == 2 and str(tmp_path / "none") in missing.stderr


def test_evaluate_force_keeps_the_fit_of_weights_from_another_dataset(tmp_path):
    own = _tiny_force_dataset(tmp_path / "own", 0)
    other = _tiny_force_dataset(tmp_path / "other", 100)
    weights = tmp_path / "lstm.pt"
    _run("train", "force", "--kind", "egg", "--data", str(own), "--out", str(weights),
         "--steps", "2")

    def fit() -> tuple[dict, str]:
        """The acc_fit in the weights and the evaluate command the card names."""
        from craniodrill.perception.force_lstm import load_force_lstm

        card = json.loads(weights.with_suffix(".json").read_text())
        evaluated = [line for line in card["reproduce"] if " evaluate force " in line]
        return load_force_lstm(weights).metadata["acc_fit"], " ".join(evaluated)

    trained_fit = fit()  # train's own fit, on the validation split; no evaluation yet
    assert trained_fit[0]["split"] == "val" and trained_fit[1] == ""
    foreign = _run("evaluate", "force", "--kind", "egg", "--data", str(other),
                   "--weights", str(weights), "--out", str(tmp_path / "e_other"))
    assert fit() == trained_fit
    assert f"{weights}: trained on another dataset than {other}" in foreign.stderr
    assert not json.loads((tmp_path / "e_other" / "force_eval.json").read_text())[
        "acc_fit_written"]
    _run("evaluate", "force", "--kind", "egg", "--data", str(other), "--weights",
         str(weights), "--out", str(tmp_path / "e_forced"), "--write-fit")
    forced, command = fit()
    assert forced["split"] == "test" and f"--data {other} " in command
    _run("evaluate", "force", "--kind", "egg", "--data", str(own), "--weights",
         str(weights), "--out", str(tmp_path / "e_own"))
    assert fit()[0]["split"] == "test" and f"--data {own} " in fit()[1]
    assert json.loads((tmp_path / "e_own" / "force_eval.json").read_text())["acc_fit_written"]


def test_reproduce_command_of_a_varied_force_recording(tmp_path):
    from craniodrill.diagrams.cli import _dataset_command

    folder = _tiny_force_dataset(tmp_path / "v", 0, {
        "trials": 3, "first_seed": 0, "mode": "oracle", "max_time_s": 600.0, "overrides": [],
        "vary_v_z": [-3e-6, -9e-6], "vary_exponent": [0.6, 1.7]})
    assert _dataset_command(folder, "force") == (
        f"craniodrill dataset force --kind egg --trials 3 --first-seed 0 --mode oracle "
        f"--max-time 600.0 --out {folder} --vary-speed 3 9 --vary-exponent 0.6 1.7")
