"""``hydrojax tune --front``: its flags refused before any computing, and the front's rows read from
a tune's results.json (made-up numbers: the reading, not the tuning, is what is tested here)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from experiments.runtime import report


def _results(rms, mx, p95, pms, gms):
    def stab(pm, gm):
        return {"loop_margins": {"min_along_task": {f"J{j}": {"pm_deg": {"value": p}, "gm_db": {"value": g}}
                                                    for j, (p, g) in enumerate(zip(pm, gm))}}}

    held = {"max": {"any": {"median": p95 / 2, "p95": p95, "p99": p95 * 1.2}}, "frac_max_under_2mm": 0.5,
            "diverged_fraction": 0.0}
    return {"after": {"errors_mm": {"rms_3d": rms, "max": {"x": mx, "y": 2 * mx, "z": mx}}},
            "before": {"errors_mm": {"rms_3d": 2 * rms, "max": {"x": mx, "y": 4 * mx, "z": mx}}},
            "heldout": {"after (tuned)": held, "before (Chang & Jung)": {**held, "max": {"any": {"p95": 2 * p95}}}},
            "stability": {"after": stab(pms, gms), "before": stab([p / 2 for p in pms], gms)},
            "training": {"stopped": "iterations", "iterations": 30}}


def test_front_row_reads_the_smallest_margins_and_the_heldout_percentiles():
    row = report.front_row("velocity", 45.0, _results(0.05, 0.1, 1.5, [50.0, 46.0, 60.0], [7.0, 6.5, 12.0]))
    assert row["pm_met_deg"] == 46.0 and row["gm_met_db"] == 6.5
    assert row["nominal_rms_3d_mm"] == 0.05 and row["nominal_max_mm"] == pytest.approx(0.2)
    assert row["heldout_max_p95_mm"] == 1.5 and row["heldout_max_p99_mm"] == pytest.approx(1.8)
    assert row["defaults"]["pm_met_deg"] == 23.0 and row["defaults"]["heldout_max_p95_mm"] == 3.0
    text = report.front_table([row])
    assert "velocity" in text and "defaults" in text and "46.0" in text


def test_front_row_of_a_run_without_reports():
    """A point whose reports were interrupted (no stability, no held-out) reads as missing values."""
    row = report.front_row("none", 30.0, {"after": None, "training": {}})
    assert row["pm_met_deg"] is None and row["heldout_max_p95_mm"] is None
    assert "-" in report.front_table([row])


@pytest.mark.parametrize("flags, what", [
    (["--front", "--front-pm", "45,abc"], "--front-pm"),
    (["--front", "--front-pm", "95"], "(0, 90)"),
    (["--front", "--front-feedforward", "none,acceleration"], "--front-feedforward"),
    (["--front", "--resume"], "does not --resume"),
    (["--front", "--objective", "nominal"], "robust objective"),
])
def test_front_flags_refused_before_computing(flags, what, tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.commands.cli", "tune", "--out", str(tmp_path / "o"), *flags],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert what in p.stderr
