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
                    "evaluate"):
        assert command in out


@pytest.mark.parametrize("hardware", [False, True], ids=["sim", "hardware"])
def test_inspect_writes_an_svg_with_the_design_names(tmp_path, hardware):
    out = tmp_path / "diagram.svg"
    _run("inspect", "--out", str(out), *(["--hardware"] if hardware else []))
    svg = out.read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    for name in ("station", "arm.position_commanded", "arm.position_measured", "arm.tool_pose"):
        assert name in svg
    if hardware:
        assert "IiwaStatusReceiver" in svg and "force_sensor.force" in svg
    else:  # the full closed loop, every block under its DESIGN.md name
        for name in ("image_completion", "fusion", "plane_fit", "z_planner", "spline", "ik",
                     "supervisor", "specimen", "force_sensor", "observer"):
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
