"""Second round of bad inputs, one group per kind of fault a new user makes, run in-process through
``experiments.commands.cli`` like tests/test_fuzz_cli.py (same case format, same checks: the exit code, one
line ``<program>: <where>: <reason>`` naming the file, key, flag, line or column, no traceback, no
lock left behind).

Kinds: numbers at their edges (nan, inf, a horizon under one control period, integers too large
for their use, in flags, configs, gains files; ``config show`` refusing what the commands refuse);
unit slips (a pressure in bar, a length in mm, an angle in degrees, PID gains that disagree with
m̄, ζ, ω_n); logs given to ``identify`` (currents beyond the valve's rating, positions in degrees,
speeds no run reaches, another sample period, repeated parameters, blank lines, a byte-order
mark, UTF-16, a non-UTF-8 byte). The output-folder faults of every program are
tests/test_outputs.py, Ctrl-C at several moments tests/test_interrupts.py. Every case here is
refused before anything is compiled.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import jax
import numpy as np
import pytest
from cases import keep_float64, refusal_tests  # noqa: F401 (keep_float64: a fixture)

from experiments.commands import cli

ARM_TOML = (Path(__file__).resolve().parents[1] / "hydrojax" / "arms" / "hydraulic_arm.toml").read_text()
GOOD = {"m_bar": [0.0016, 0.0064, 0.0016, 0.0016, 0.0001, 0.0008], "zeta": [1.0] * 6, "omega_n": [20.0] * 6}
BIG = int("7" * 400)  # a 400-digit integer
Q_NOM = [0.0, 0.501087, -0.962551, 0.962551, 0.0, 0.0]  # the built-in arm's start pose [rad, m, rad ...]


def _arm(old: str, new: str) -> str:
    assert old in ARM_TOML, old
    return ARM_TOML.replace(old, new, 1)


def _arm_key(key: str, value: str) -> str:
    """The built-in actuator table with the array of ``key`` replaced by ``value``."""
    a = ARM_TOML.index(f"\n{key} = [") + 1
    b = ARM_TOML.index("\n]", a) + 2
    return ARM_TOML[:a] + f"{key} = {value}" + ARM_TOML[b:]


def _pid(**change):
    """A gains file as ``hydrojax tune`` writes it (Kp, Ki, Kd at L = 1 ms, eq. 9), ``change`` applied."""
    Kd = np.array(GOOD["m_bar"]) / 1e-3
    doc = {**GOOD, "Kp": (2 * 20.0 * Kd).tolist(), "Ki": (400.0 * Kd).tolist(), "Kd": Kd.tolist(), "L": 1e-3}
    for key, (j, value) in change.items():
        doc[key] = list(doc[key])
        doc[key][j] = value
    return doc


def _log(rows: int = 120, L: float = 1e-3, edit=None, blank_at=(), head: bytes = b"", enc: str = "utf-8") -> bytes:
    """A log of the built-in arm at rest in its start pose (t, q_1..q_6, u_1..u_6); ``edit(k, q, u)``
    changes row k; blank lines inserted before the rows of ``blank_at``."""
    lines = ["t," + ",".join(f"q_{j}" for j in range(1, 7)) + "," + ",".join(f"u_{j}" for j in range(1, 7))]
    for k in range(rows):
        q, u = list(Q_NOM), [0.0] * 6
        if edit is not None:
            edit(k, q, u)
        if k in blank_at:
            lines.append("")
        lines.append(",".join(f"{x:.9g}" for x in [k * L, *q, *u]))
    return head + ("\n".join(lines) + "\n\n\n").encode(enc)


def _current(k, q, u):
    if k == 60:
        u[2] = 1000.0  # in µA? 100 times the 10 mA rating


def _degrees(k, q, u):
    q[2], q[3] = np.degrees(Q_NOM[2]), np.degrees(Q_NOM[3])  # the forearm joints in degrees


def _jump(k, q, u):
    if k >= 70:
        q[0] = 0.5  # 0.5 rad in one period: 50 rad/s over 10 ms, the no-load speed is 0.26 rad/s


def _text_at_line_12(k, q, u):
    pass


LOG = "{d}/l.csv"
ID = ["identify", "--log", LOG]

# (id, command line, files, setup, exit code, regex on the last stderr line)
NUMBERS = [
    ("sim-horizon-nan", ["simulate", "--horizon", "nan"], {}, None, 2, r"^hydrojax simulate: --horizon: must be a finite number, got nan"),
    ("sim-horizon-inf", ["simulate", "--horizon", "inf"], {}, None, 2, r"--horizon: must be a finite number, got inf"),
    ("sim-horizon-under-one-period", ["simulate", "--horizon", "1e-4"], {}, None, 2, r"--horizon: 0.0001 s is shorter than one control period \(controller\.L = 1 ms\)"),
    ("mc-horizon-under-one-period", ["montecarlo", "--horizon", "1e-4"], {}, None, 2, r"--horizon \(montecarlo\.horizon\): 0.0001 s is shorter than one control period"),
    ("mc-n-too-large", ["montecarlo", "--n", "3000000000"], {}, None, 2, r"--n \(montecarlo\.n\): 3000000000 is too large \(at most 2147483647\)"),
    ("mc-seed-400-digits", ["montecarlo", "--seed", str(BIG)], {}, None, 2, r"--seed \(montecarlo\.seed\): a 400-digit integer is too large"),
    ("tune-iterations-too-large", ["tune", "--iterations", "99999999999"], {}, None, 2, r"--iterations \(tuning\.iterations\): 99999999999 is too large"),
    ("stab-points-too-many", ["stability", "--points", "1000000000000"], {}, None, 2, r"--points: must be at most 100000"),
    ("sim-gains-400-digits", ["simulate", "--gains", "{d}/g.json"], {"g.json": '{"m_bar": [' + str(BIG) + ', 1, 1, 1, 1, 1], "zeta": [1, 1, 1, 1, 1, 1], "omega_n": [20, 20, 20, 20, 20, 20]}'}, None, 2, r"--gains: .*g\.json: m_bar\[0\]: a 400-digit integer is too large for a gain"),
    ("sim-gains-1e999", ["simulate", "--gains", "{d}/g.json"], {"g.json": json.dumps(GOOD).replace("20.0", "1e999", 1)}, None, 2, r"--gains: .*g\.json: .*omega_n"),
    ("sim-gains-L-nan", ["simulate", "--gains", "{d}/g.json"], {"g.json": json.dumps(GOOD)[:-1] + ', "L": NaN}'}, None, 2, r"--gains: .*g\.json: L must be a number of seconds > 0"),
    ("sim-config-400-digits", ["simulate", "--config", "{d}/c.toml"], {"c.toml": f"[task]\nradius = {BIG}\n"}, None, 2, r"c\.toml: task\.radius: a 400-digit integer is too large"),
    ("sim-config-substeps-huge", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nsubsteps = 3000000000\n"}, None, 2, r"c\.toml: plant\.substeps: 3000000000 is too large"),
    ("mc-config-param-400-digits", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": f"[montecarlo.params]\nP_s = {{dist = \"uniform\", low = 1, high = {BIG}}}\n"}, None, 2, r"c\.toml: montecarlo\.params\.P_s\.high: a 400-digit integer is too large"),
    ("mc-config-horizon-under-one-period", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo]\nhorizon = 0.0005\n"}, None, 2, r"c\.toml: montecarlo\.horizon: 0.0005 s is shorter than one control period"),
    ("val-payload-inf", ["validate", "--payload", "inf"], {}, None, 2, r"--payload \(arm\.payload\): must be finite"),
    ("val-samples-too-many", ["validate", "--samples", "10000000000"], {}, None, 2, r"--samples: must be at most 1000000"),
    ("mc-host-devices-too-many", ["montecarlo", "--host-devices", "100000"], {}, None, 2, r"--host-devices: must be at most 4096"),
    ("study-accel-m-bar-scale-inf", ["studies.accel_tdc", "--m-bar-scale", "inf"], {}, None, 2, r"--m-bar-scale: must be a finite number, got inf"),
    ("study-accel-cutoff-inf", ["studies.accel_tdc", "--cutoffs", "10,inf"], {}, None, 2, r"--cutoffs: every cut-off must be a finite number > 0 Hz"),
    ("study-certificate-at-nan", ["studies.certificate", "--at", "nan"], {}, None, 2, r"--at: must be a finite number, got nan"),
    ("study-close-loop-horizon-under-one-period", ["studies.close_loop", "--horizon", "1e-4"], {}, None, 2, r"--horizon: 0.0001 s is shorter than one control period"),
    ("study-close-loop-no-plants", ["studies.close_loop", "--plants", "0"], {}, None, 2, r"--plants: must be >= 1, got 0"),
    ("study-close-loop-plants-too-many", ["studies.close_loop", "--plants", "100000"], {}, None, 2, r"--plants: must be at most 10000"),
    ("study-close-loop-max-windows-negative", ["studies.close_loop", "--max-windows", "-1"], {}, None, 2, r"--max-windows: must be >= 0, got -1"),
    ("study-compare-budget-inf", ["studies.compare_optimisers", "--budget", "inf"], {}, None, 2, r"--budget: must be a finite number"),
    ("study-default-gains-zeta-nan", ["studies.default_gains", "--zeta", "nan"], {}, None, 2, r"--zeta: must be a finite number"),
    ("study-bench-grad-seconds-inf", ["studies.bench_grad", "--seconds", "inf", "--out", "{d}/rows.json"], {}, None, 2, r"--seconds: must be a finite number"),
    ("study-plausibility-n-too-large", ["studies.plausibility", "--n", "3000000000"], {}, None, 2, r"--n: must be at most 2147483647"),
    ("config-show-horizon-under-one-period", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo]\nhorizon = 0.0005\n"}, None, 2, r"montecarlo\.horizon: 0.0005 s is shorter"),
    ("config-show-urdf-missing", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nurdf = \"{d}/no.urdf\"\n"}, None, 2, r"^hydrojax config: arm\.urdf: .*no\.urdf"),
    ("config-show-gain-count", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nm_bar = [0.003, 0.01]\n"}, None, 2, r"controller\.m_bar: expected 1 or 6 values"),
    ("config-show-task-too-long", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[task]\nrevolutions = 1e7\n"}, None, 2, r"task \(.*control periods.*needs about .* more than"),
    ("config-show-params-not-toml", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": "[supply\n"}, None, 2, r"arm\.params .*p\.toml: not valid TOML"),
]
UNITS = [
    ("sim-supply-in-bar", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm("P_s = 210e5", "P_s = 210.0")}, None, 2, r"\[supply\] P_s: 210 is a supply pressure \[Pa\] below 1 bar: it looks like a value in bar"),
    ("tune-relief-in-bar", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_key("P_relief", "231.0")}, None, 2, r"\[actuators\] P_relief: 231 .*below 1 bar: it looks like a value in bar"),
    ("stab-bulk-modulus-in-MPa", ["stability", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_key("beta_e", "1600.0")}, None, 2, r"\[actuators\] beta_e: 1600 .*bar or MPa"),
    ("config-show-spool-in-mm", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_key("K_v", "0.04")}, None, 2, r"\[actuators\] K_v: 0.04 .*mm/mA"),
    ("sim-radius-in-mm", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nradius = 300.0\n"}, None, 2, r"task\.radius: 300 m is larger than any arm's circle .*it looks like mm"),
    ("mc-centre-in-mm", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[task]\ncentre = [2600.0, 0.0, 1950.0]\n"}, None, 2, r"task\.centre\[0\]: 2600 m is farther than any arm reaches .*looks like mm"),
    ("config-show-q-nominal-in-degrees", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[task]\nq_nominal = [0.0, 0.501087, -55.15, 55.15, 0.0, 0.0]\n"}, None, 2, r"task\.q_nominal\[2\]: -55.15 is beyond one turn .*looks like degrees \(-55.15 deg = -0.96\d* rad\)"),
    ("sim-gains-Kp-edited", ["simulate", "--gains", "{d}/g.json"], {"g.json": _pid(Kp=(1, 999.0))}, None, 2, r"--gains: .*g\.json: Kp\[1\] = 999 disagrees with m_bar, zeta, omega_n \(256 at L = 0.001 s, eq. 9\); hydrojax uses m_bar, zeta, omega_n"),
    ("stab-gains-Kd-edited", ["stability", "--gains", "{d}/g.json"], {"g.json": _pid(Kd=(0, 3.2))}, None, 2, r"--gains: .*Kd\[0\] = 3.2 disagrees with m_bar, zeta, omega_n \(1.6 at"),
    ("mc-gains-Ki-string", ["montecarlo", "--gains", "{d}/g.json"], {"g.json": _pid(Ki=(0, "x"))}, None, 2, r"--gains: .*Ki must be a list of 6 numbers"),
]
LOGS = [
    ("id-current-100x", ID, {"l.csv": _log(edit=_current)}, None, 2, r"l\.csv, line 62, column u_3: 1000 mA is 100 times the valve's rated current \(10 mA\); the currents must be in mA"),
    ("id-positions-in-degrees", ID, {"l.csv": _log(edit=_degrees)}, None, 2, r"line 2, column q_3: -55.15\d* rad is outside joint 3's range .*it looks like degrees"),
    ("id-speed-unreachable", ID, {"l.csv": _log(edit=_jump)}, None, 2, r"line 72, column q_1: the joint moves at 50 rad/s over 10 ms, 192 times its no-load speed"),
    ("id-period-not-the-config", ID, {"l.csv": _log(L=2e-3)}, None, 2, r"l\.csv, column t: sampled every 2 ms, the config's controller\.L is 1 ms; set controller\.L = 0\.002"),
    ("id-params-twice", ID + ["--params", "beta_e,Cd_w,beta_e"], {"l.csv": _log()}, None, 2, r"--params: beta_e given twice"),
    ("id-log-twice", ID + ["--log", "{d}/./l.csv"], {"l.csv": _log()}, None, 2, r"--log: .*/\./l\.csv given twice \(as .*/l\.csv before\)"),
    ("id-params-empty", ID + ["--params", " , "], {"l.csv": _log()}, None, 2, r"--params: no parameter named"),
    ("id-max-windows-negative", ID + ["--max-windows", "-1"], {"l.csv": _log()}, None, 2, r"--max-windows: must be >= 0"),
    ("id-calibration-below-one", ID + ["--calibration", "0.5"], {"l.csv": _log()}, None, 2, r"--calibration: must be >= 1"),
    ("id-calibration-nan", ID + ["--calibration", "nan"], {"l.csv": _log()}, None, 2, r"--calibration: must be a finite number"),
    ("id-window-too-long", ID + ["--window", "100000000"], {"l.csv": _log()}, None, 2, r"--window: must be at most 10000000"),
    ("id-blank-lines-then-bad-row", ID, {"l.csv": _log(blank_at=(3, 5)).replace(b"\n0.009,", b"\n0.009x,")}, None, 2, r"l\.csv, line 13, column t: not a number \('0.009x'\)"),
    ("id-bom-accepted", ID, {"l.csv": _log(edit=_current, head=b"\xef\xbb\xbf")}, None, 2, r"line 62, column u_3: 1000 mA"),
    ("id-utf16", ID, {"l.csv": _log(enc="utf-16")}, None, 2, r"l\.csv: UTF-16 text \(byte-order mark ff fe\); save the log as UTF-8"),
    ("id-latin1-byte", ID, {"l.csv": _log().replace(b"\n0.004,", b"\n0.004\xb0,")}, None, 2, r"l\.csv, line 6: not UTF-8 text \(byte 0xb0 at offset \d+\)"),
    ("id-dropped-row", ID, {"l.csv": re.sub(rb"\n0\.04,[^\n]*", b"", _log(), count=1)}, None, 2, r"l\.csv, line 42, column t: t = 0.041 s after 0.039 s; 2 periods: 1 row\(s\) missing before this line"),
    ("id-log-is-a-folder", ["identify", "--log", "{d}/sub"], {"sub/x": ""}, None, 2, r"log file not found: .*sub \(a folder\)"),
]
KINDS = {"numbers at the edges": NUMBERS, "unit slips": UNITS, "logs": LOGS}
test_every_kind_has_new_cases, test_refused_with_one_clear_line = refusal_tests(KINDS, least=10)


def test_a_gains_file_as_tune_writes_it_is_accepted(tmp_path):
    """The other side of the Kp/Ki/Kd check: ``save_gains`` output (Kp, Ki, Kd at its L) loads at
    the L it was made for (a run of another L refuses it: tests/test_fuzz_third_round.py)."""
    from experiments.runtime import gains_io
    from hydrojax.controllers import Gains

    g = Gains(*(jax.numpy.asarray(GOOD[k]) for k in ("m_bar", "zeta", "omega_n")))
    for L in (1e-3, 2e-3):
        gains_io.save_gains(tmp_path / "g.json", g, L)
        back = gains_io.load_gains(tmp_path / "g.json", 6, L)
        np.testing.assert_array_equal(np.asarray(back.m_bar), GOOD["m_bar"])
    assert gains_io.load_gains(tmp_path / "g.json", 6, None).zeta.shape == (6,)


def test_a_log_with_blank_lines_and_a_bom_reads_as_without(tmp_path):
    from hydrojax.io import runlog

    (tmp_path / "a.csv").write_bytes(_log())
    (tmp_path / "b.csv").write_bytes(_log(blank_at=(3, 50), head=b"\xef\xbb\xbf"))
    a, b = runlog.read_log(tmp_path / "a.csv", 6), runlog.read_log(tmp_path / "b.csv", 6)
    for x, y in zip(a[:4], b[:4]):
        np.testing.assert_array_equal(x, y)
    assert b.line(2) == 4 and b.line(3) == 6 and a.line(3) == 5  # blank lines keep the file's numbering


def test_identify_maps_a_linear_algebra_failure_to_what_was_solved(monkeypatch):
    from tuning import identify as idf

    def fail(*a, **kw):
        raise np.linalg.LinAlgError("Eigenvalues did not converge")

    monkeypatch.setattr(idf, "_identify", fail)
    with pytest.raises(ValueError, match=r"^identify: the least-squares fit failed while solving the Gauss-Newton "
                                         r"normal equations of the parameters \(Eigenvalues did not converge\)"):
        idf.identify(None, None, [])


def test_a_subset_of_windows_is_evenly_spaced():
    from hydrojax.io.runlog import RunLog
    from tuning import identify as idf

    K, n = 1001, 2
    t = np.arange(K) * 1e-3
    q = np.tile(t[:, None], (1, n))
    lg = RunLog(t=t, q=q, u=np.zeros((K, n)), P_L=None)
    all_w = idf.make_windows([lg], 100, 5)
    some = idf.make_windows([lg], 100, 5, max_windows=4)
    assert all_w.q.shape[0] == 10 and some.q.shape[0] == 4
    starts = np.asarray(some.q0[:, 0]) / 1e-3
    np.testing.assert_allclose(starts, [0, 300, 600, 900], atol=1e-9)  # windows 0, 3, 6, 9 of 10


@pytest.mark.slow
def test_identify_on_a_subset_of_windows_shows_progress_and_writes_strict_json(tmp_path, capsys):
    """A simulated log of 0.6 s (5 windows of 100 periods) fitted on 2 of them: progress lines
    (iteration, cost, seconds per iteration, estimated time), the subset in results.json, and no
    ``Infinity`` in it (an undetermined interval's upper end is null, listed in non_finite)."""
    log, out = tmp_path / "run.csv", tmp_path / "id"
    assert cli.main(["simulate", "--horizon", "0.6", "--log", str(log), "--out", str(tmp_path / "sim"),
                     "--no-figures"]) == 0
    capsys.readouterr()
    rc = cli.main(["identify", "--log", str(log), "--params", "beta_e,payload", "--window", "100", "--max-windows", "2",
                   "--iterations", "3", "--no-figures", "--out", str(out)])
    got = capsys.readouterr()
    assert rc == 0, got.err
    assert "fitting 2 of the 5 windows (--max-windows), evenly spaced; --max-windows 0 fits all" in got.out
    assert re.search(r"fit 1/2: iteration 1/3, cost [0-9.e+-]+, [0-9.]+ s \(compilation included\)", got.out), got.out
    later = re.findall(r"fit [12]/2: iteration [23]/3, .*", got.out)  # when the fit went on (it may converge first)
    assert all(re.fullmatch(r"fit [12]/2: iteration [23]/3, cost [0-9.e+-]+, [0-9.]+ s/iteration, at most about \d+ s "
                            r"for the fit \(\d+ s left\)", x) for x in later), later
    doc = json.loads((out / "results.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in results.json"))
    assert doc["fit"]["windows"] == 2
    # the same fit uncalibrated: the intervals' half-widths in log-factor are the calibration's times smaller
    rc = cli.main(["identify", "--log", str(log), "--params", "beta_e,payload", "--window", "100", "--max-windows", "2",
                   "--iterations", "3", "--no-figures", "--calibration", "1", "--out", str(tmp_path / "id1")])
    assert rc == 0, capsys.readouterr().err
    raw = json.loads((tmp_path / "id1" / "results.json").read_text())
    k = doc["fit"]["calibration"]
    assert raw["fit"]["calibration"] == 1.0 and k >= 1.0
    for a, b in zip(doc["parameters"], raw["parameters"]):
        assert a["estimate"] == pytest.approx(b["estimate"], rel=1e-12)  # the fit itself is the same
        assert a["std_log_gauss_newton"] == pytest.approx(b["std_log_gauss_newton"], rel=1e-9)
        if a["ci95"][1] is not None and b["ci95"][1] is not None:
            assert a["std_log"] == pytest.approx(k * b["std_log"], rel=1e-9)
            assert math.log(a["ci95"][1] / a["estimate"]) == pytest.approx(1.959964 * a["std_log"], rel=1e-5)
    for i, row in enumerate(doc["parameters"]):
        if row["ci95"][1] is None:
            assert f"parameters[{i}].ci95[1]" in doc["non_finite"]


def test_identify_fits_without_profiles_unless_asked(tmp_path, capsys, monkeypatch):
    """The profile-likelihood intervals are off by default and ``--profile`` turns them on: the
    fit receives the choice (the fit itself stopped at once here)."""
    import tuning.identify as idf

    seen = []

    def stop(model, opts, logs, *, names, cfg, progress=None):
        seen.append(cfg.profile)
        raise ValueError("stopped by the test")

    monkeypatch.setattr(idf, "identify", stop)
    (tmp_path / "l.csv").write_bytes(_log())
    for extra in ([], ["--profile"]):
        rc = cli.main(["identify", "--log", str(tmp_path / "l.csv"), "--no-figures", "--out", str(tmp_path / "o"), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and "stopped by the test" in err, err
    assert seen == [False, True]
