"""The per-trial report: its math on hand-made cases, and `simulate --report` end to end."""

from __future__ import annotations

import numpy as np
import pytest

from craniodrill.diagrams.cli import main
from craniodrill.diagrams.report import (
    FIGURES,
    circle_center,
    depth_below_contact,
    force_landscape,
    lstm_against_truth,
    point_angles_deg,
    stop_progress,
)


def test_circle_center_is_exact_on_a_quarter_arc_off_the_origin():
    phi = np.linspace(0.3, 0.3 + np.pi / 2, 40)
    xy = np.column_stack([0.012 + 0.004 * np.cos(phi), -0.007 + 0.004 * np.sin(phi)])
    assert circle_center(xy) == pytest.approx([0.012, -0.007], abs=1e-12)


def test_point_angles_follow_the_drill_index_convention():
    from craniodrill.systems.fusion import drill_index_of

    n = 320
    angles = np.radians(point_angles_deg(n))
    for i in (0, 1, 100, 319):
        tip = np.array([np.cos(angles[i]), np.sin(angles[i])]) * 0.004
        assert drill_index_of(tip, np.zeros(2), n) == i


def test_stop_progress_and_depth_below_contact_on_hand_made_rows():
    c = np.array([[0.0, 0.0, 0.0, 0.0], [0.9, 0.85, 0.84, 0.0], [1.0, 1.0, 1.0, 0.86]])
    assert stop_progress(c).tolist() == [0.0, 0.5, 1.0]
    z = np.array([0.0, -1e-4, -2e-4, -5e-4, -6e-4])
    completion = np.array([0.0, 0.0, 0.1, 0.5, 0.9])
    depth = depth_below_contact(z, completion)
    assert np.isnan(depth[:2]).all()
    assert depth[2:] == pytest.approx([0.0, 3e-4, 4e-4])
    assert np.isnan(depth_below_contact(z, np.zeros(5))).all()  # never touched


def test_lstm_against_truth_reads_the_point_one_ahead_and_wraps():
    truth = np.array([[0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8], [0.9, 1.0, 0.0, 0.2]])
    t = np.array([0.0, 0.5, 1.0])
    signals = {
        "c_force": (t, np.array([[0.11, 0.0], [0.22, 0.0], [0.33, 0.0]])),
        "c_force_valid": (t, np.array([[0.0], [1.0], [1.0]])),
        "drill_index": (t, np.array([[0.0], [3.0], [1.0]])),
        "c_true": (t, truth),
    }
    result = lstm_against_truth(signals)
    assert result["t"].tolist() == [0.5, 1.0]
    assert result["predicted"].tolist() == [0.22, 0.33]
    assert result["truth"].tolist() == [0.5, 0.0]  # index 3 + 1 wraps to 0; 1 + 1 is 2
    assert lstm_against_truth({"c_force": signals["c_force"]}) is None


def test_force_landscape_takes_the_last_turn_and_unwraps_the_angle():
    t = np.arange(0, 32, 0.5)
    phi = -np.pi + 2 * np.pi * t / 16.0  # one turn per 16 s from -180 deg
    tip = np.column_stack([0.004 * np.cos(phi), 0.004 * np.sin(phi), np.zeros_like(t)])
    force = np.column_stack([t, t, t])
    landscape = force_landscape(tip, force, np.zeros(2), 16.0, t)
    assert landscape["t"][0] == 16.0 and landscape["t"][-1] == t[-1]
    assert landscape["angle_deg"][0] == 0.0
    assert np.all(np.diff(landscape["angle_deg"]) > 0)  # unwrapped across +-180 deg
    assert landscape["angle_deg"][-1] == pytest.approx(360.0 * 15.5 / 16.0)


def test_simulate_report_writes_the_figures_and_the_page(tmp_path):
    out = tmp_path / "run"
    code = main(["simulate", "--quiet", "--report", "--out", str(out),
                 "--set", "perception.mode=image_force", "--set", "simulation.max_time_s=18"])
    assert code == 0
    for name in FIGURES:
        data = (out / "report" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    page = (out / "report" / "index.html").read_text()
    assert all(f'src="{name}"' in page for name in FIGURES)
    assert "timeout" in page and "specimen model" in page


def test_report_names_the_missing_file(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 1
    assert "signals.lcm: missing" in capsys.readouterr().err
