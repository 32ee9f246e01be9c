"""``craniodrill replay``: the controller re-run on a recorded hardware log reproduces the
estimates it published, and is held against the emulator's ground truth."""

from __future__ import annotations

import json

import lcm as lcm_python
import pytest

from craniodrill.diagrams.cli import main
from craniodrill.diagrams.scenario import load_scenario
from craniodrill.hardware.channel_log import ALL_CHANNELS_LOG
from craniodrill.hardware.emulator import TRUTH_LOG
from craniodrill.hardware.loopback import run_stepped_pair
from craniodrill.hardware.replay import ReplayError, read_recorded_run, replay_run

STEP = 0.005
DURATION = 20.0  # s: past the force network's first full window (16 s)
OVERRIDES = ["simulation.progress=false", "perception.mode=image_force",
             "perception.image_threads=1", "hardware.log_camera_every=1"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 20 s stepped controller + emulator run over memq, with both logs."""
    root = tmp_path_factory.mktemp("recorded")
    scenario = load_scenario(overrides=OVERRIDES)
    run_stepped_pair(scenario, DURATION, out_dir=root / "controller",
                     truth_log=root / TRUTH_LOG, step_s=STEP)
    return root, scenario


def test_the_replay_reproduces_what_the_controller_published(recorded, tmp_path):
    root, scenario = recorded
    summary = replay_run(scenario, root / "controller", tmp_path, root / TRUTH_LOG)
    original = summary["against_original"]
    assert original["matched"] >= 10 * (DURATION - 1)  # DRILL_STATUS at 10 Hz
    # The same inputs at the same controller times: the same estimates, force network
    # included (c moves by ~1e-3 a tick while drilling, so a tick's slip would show).
    assert original["max_abs_difference"] < 1e-6
    assert original["first_apart_s"] is None
    assert summary["camera_lost_check"] == "on"
    truth = summary["against_truth"]
    assert truth["replay"]["mae"] == pytest.approx(truth["original"]["mae"], abs=1e-6)
    # The replay drove no arm: its commands are only in its own log, not the recording.
    recording = read_recorded_run(root / "controller")
    assert all(channel != "ARM8_COMMAND" for _, channel, _ in recording.inputs)
    replayed = read_recorded_run(tmp_path)
    assert replayed.clock_offset_s == pytest.approx(recording.clock_offset_s, abs=0.01)


def test_the_command_line_replays_a_run_folder(recorded, tmp_path, capsys):
    root, _ = recorded
    overrides = [item for override in OVERRIDES for item in ("--set", override)]
    code = main(["replay", str(root / "controller" / ALL_CHANNELS_LOG), *overrides,
                 "--set", "simulation.max_time_s=5", "--out", str(tmp_path)])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["simulated_time_s"] == pytest.approx(5.0, abs=0.01)
    assert summary["against_original"]["max_abs_difference"] < 1e-6
    assert json.loads(capsys.readouterr().out)["replay_of"] == str(root / "controller")


def test_a_folder_without_a_log_is_named(tmp_path, capsys):
    assert main(["replay", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err.strip()
    assert str(tmp_path / ALL_CHANNELS_LOG) in error and "\n" not in error


def test_a_log_without_the_controllers_status_names_the_channel(tmp_path):
    log = lcm_python.EventLog(str(tmp_path / ALL_CHANNELS_LOG), "w", overwrite=True)
    log.write_event(1_000_000, "ARM8_STATUS", b"\x00" * 8)
    log.close()
    with pytest.raises(ReplayError, match="no DRILL_STATUS messages"):
        read_recorded_run(tmp_path)
