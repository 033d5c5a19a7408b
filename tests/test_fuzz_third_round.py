"""Third round of bad inputs, on what the last round added, one group per class of fault (the case
format and checks of tests/test_fuzz_reliability.py: the exit code, one line ``<program>: <where>:
<reason>`` naming the file, key, flag, line or column, no traceback, no lock left behind):

- units and ranges: load pressures not in Pa, a controller clock that does not start at 0 (accepted),
  a tool path CSV in mm or not in UTF-8, a config in UTF-16 or with a byte-order mark (read), a folder
  given for a file (arm.urdf, task.path, the output folder's lock),
  valve dead band and hysteresis against the rated current, a dither beyond the driver's class, plant
  steps below a microsecond, training windows shorter than their skip;
- options that contradict each other (``config show`` refusing what the commands refuse): rk4 with
  the sampled plants' sticking friction, a dither above the substeps' Nyquist frequency or one that
  ``identify`` cannot replay, a gains file made for another control period or joint order;
- the lab tools on what they did not write: ``python -m experiments.results`` on partial or foreign
  JSON, an unwritable --docs, commands that failed under --run; ``plausibility --from`` on JSON that
  is no Monte Carlo result.

Every case here is refused (or accepted) before anything is compiled. The verdict rules are
``test_verdict_*`` below; signals tests/test_signals.py; the docs' outputs test_outputs_*.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest

from cases import keep_float64, refusal_tests, run_program, write_files  # noqa: F401 (keep_float64: a fixture)
from experiments.commands import cli
from experiments.runtime import session

ROOT = Path(__file__).resolve().parents[1]
ARM_TOML = (ROOT / "hydrojax" / "arms" / "hydraulic_arm.toml").read_text()
Q_NOM = [0.0, 0.501087, -0.962551, 0.962551, 0.0, 0.0]  # the built-in arm's start pose
GAINS = {"m_bar": [0.0016, 0.0064, 0.0016, 0.0016, 0.0001, 0.0008], "zeta": [1.0] * 6, "omega_n": [20.0] * 6}
JOINTS = ["j1_base_yaw", "j2_lift", "j3_shoulder_pitch", "j4_elbow_pitch", "j5_wrist_roll", "j6_tool_roll"]


def _arm_key(key: str, value: str) -> str:
    """The built-in actuator table with the array of ``key`` replaced by ``value``."""
    a = ARM_TOML.index(f"\n{key} = [") + 1
    b = ARM_TOML.index("\n]", a) + 2
    return ARM_TOML[:a] + f"{key} = {value}" + ARM_TOML[b:]


def _params(key, value):
    return {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_key(key, value)}


def _log(rows=120, L=1e-3, t0="0", P=None, u_slip_at=None) -> bytes:
    """A log of the built-in arm at rest in its start pose; ``t0``: the clock's first reading (a
    decimal string, the rows ``L`` apart in exact decimals); ``P``: the 6 load pressures of every row
    (None: no P_L columns); ``u_slip_at``: a row whose u_3 is 1000 mA (100 times the rating)."""
    from decimal import Decimal

    head = ["t", *(f"q_{j}" for j in range(1, 7)), *(f"u_{j}" for j in range(1, 7))]
    head += [f"P_L_{j}" for j in range(1, 7)] if P is not None else []
    lines = [",".join(head)]
    for k in range(rows):
        u = [0.0] * 6
        if k == u_slip_at:
            u[2] = 1000.0
        t = Decimal(t0) + k * Decimal(repr(L))
        lines.append(",".join([str(t), *(f"{x:.9g}" for x in Q_NOM + u), *(f"{x:.9g}" for x in (P or []))]))
    return ("\n".join(lines) + "\n").encode()


def _gains(**extra):
    return {**GAINS, **extra}


LOG, ID = "{d}/l.csv", ["identify", "--log", "{d}/l.csv"]
SIM_CFG = ["simulate", "--config", "{d}/c.toml"]
SHOW = ["config", "show", "--config", "{d}/c.toml"]
HELD = [0.0, 8.0e6, 5.0e6, -3.0e6, 0.0, 0.0]  # [Pa] load pressures of the arm holding its payload

# (id, command line, files, exit code, regex on the last stderr line)
UNITS = [
    ("id-pressures-in-MPa", ID, {"l.csv": _log(P=[p / 1e6 for p in HELD])}, 2,
     r"l\.csv, line 2, column P_L_2: the largest load pressure of the log is 8 Pa, .* it looks like bar, MPa or psi; the pressures must be in Pa"),
    ("id-pressures-in-psi", ID, {"l.csv": _log(P=[p / 6894.76 for p in HELD])}, 2, r"column P_L_2: the largest load pressure of the log is 1160\.\d* Pa.*looks like bar, MPa or psi"),
    ("id-pressures-in-mbar-too-large", ID, {"l.csv": _log(P=[p / 100 * 1e3 for p in HELD])}, 2,
     r"line 2, column P_L_2: 8e\+07 Pa is 3\.81 times the supply pressure \(2\.1e\+07 Pa\): no load pressure of this arm"),
    ("id-pressures-all-zero", ID, {"l.csv": _log(P=[0.0] * 6)}, 2, r"largest load pressure of the log is 0 Pa.*leave the P_L columns out when they were not measured"),
    ("id-clock-since-boot-accepted", ID, {"l.csv": _log(t0="86400.5", u_slip_at=60)}, 2, r"l\.csv, line 62, column u_3: 1000 mA is 100 times"),
    ("id-unix-clock-accepted", ID, {"l.csv": _log(t0="1766384000.000", P=HELD, u_slip_at=7)}, 2, r"line 9, column u_3: 1000 mA"),
    ("sim-dead-band-above-rated", SIM_CFG, _params("dead_zone", "12.0"), 2,
     r"\[nonlinearities\] dead_zone: 12 mA \(joint 1\) is 1\.2 times the valve's rated current \(10 mA, \[actuators\] u_max\).*at most 25% of it \(2\.5 mA\)"),
    ("mc-dead-band-in-uA", ["montecarlo", "--config", "{d}/c.toml"], _params("dead_zone", "[0.02, 0.02, 20.0, 0.02, 0.02, 0.02]"), 2, r"dead_zone: 20 mA \(joint 3\) is 2 times"),
    ("show-hysteresis-half-the-rating", SHOW, _params("hysteresis", "[0.1, 0.1, 0.1, 0.1, 5.0, 0.1]"), 2, r"hysteresis: 5 mA \(joint 5\) is 0\.5 times .*under 3 % of it: at most 30%"),
    ("tune-dither-beyond-the-class", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nsubsteps = 10\ndither_mA = 4.0\ndither_hz = 200.0\n"}, 2,
     r"plant\.dither_mA: 4 mA is 0\.4 times the valves' rated current \(10 mA, \[actuators\] u_max\).*at most 2\.5 mA"),
    ("show-dither-at-the-rating", SHOW, {"c.toml": "[plant]\nsubsteps = 10\ndither_mA = 10.0\ndither_hz = 100.0\n"}, 2, r"plant\.dither_mA: 10 mA is 1 times"),
    ("sim-substeps-nanoseconds", SIM_CFG, {"c.toml": "[plant]\nsubsteps = 200000\n"}, 2,
     r"plant\.substeps: 200000 substeps of controller\.L = 1 ms is a plant step of 5e-09 s, below 1 µs .*give at most 1000"),
    ("show-substeps-at-a-fast-L", SHOW, {"c.toml": "[controller]\nL = 1e-4\n[plant]\nsubsteps = 500\n"}, 2, r"plant step of 2e-07 s, below 1 µs .*give at most 100$"),
    ("show-plant-steps-too-many", SHOW, {"c.toml": "[plant]\nsubsteps = 1000\n[task]\nrevolutions = 20.0\n"}, 2,
     r"plant\.substeps: 1,44\d,\d\d\d control periods of 1 ms \(14\d\d(\.\d+)? s\) × 1000 plant substeps is 1\.44e\+09 plant steps per rollout, more than 1e\+09"),
    ("show-path-csv-in-mm", SHOW, {"c.toml": "[task]\npath = \"p.csv\"\n", "p.csv": "t,x,y,z\n0,2600,0,1950\n1,2610,0,1950\n"}, 2,
     r"p\.csv, line 2: x, y, z \[2600\.0, 0\.0, 1950\.0\] m: farther than any arm reaches \(> 50 m from the base\): positions are in m \(mm given\?\)"),
    ("sim-path-csv-latin1", SIM_CFG, {"c.toml": "[task]\npath = \"p.csv\"\n", "p.csv": b"t,x,y,z\n0,2.6,0,1.95\xb0\n"}, 2, r"p\.csv: not UTF-8 text \(invalid start byte at byte 20\)"),
    ("show-config-utf16", SHOW, {"c.toml": "[task]\nradius = 0.3\n".encode("utf-16")}, 2, r"c\.toml: not valid TOML \(UTF-16 text, byte-order mark ff fe\); save the config as UTF-8"),
    ("show-config-bom-then-bad-key", SHOW, {"c.toml": b"\xef\xbb\xbf[task]\nradius = 300.0\n"}, 2, r"task\.radius: 300 m is larger than any arm's circle"),
    ("show-urdf-a-folder", SHOW, {"c.toml": "[arm]\nurdf = \"{d}/arm\"\n", "arm/x.urdf": "<robot/>"}, 2, r"c\.toml: arm\.urdf: .*/arm is a folder, expected a URDF file"),
    ("sim-path-a-folder", SIM_CFG, {"c.toml": "[task]\npath = \"paths\"\n", "paths/a.csv": "t,x,y,z\n"}, 2, r"task\.path: .*/paths is a folder, expected a tool path \(CSV\)"),
    ("sim-lock-a-folder", ["simulate", "--out", "{d}/o2"], {"o2/.hydrojax.lock/x": "1"}, 2, r"--out .*/o2: .*/o2/\.hydrojax\.lock is a folder, not a lock hydrojax wrote"),
    ("tune-robust-window-under-skip", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning.robust]\nwindow_s = 0.4\n"}, 2,
     r"tuning\.robust\.window_s: a window of 0\.4 s leaves less than one control period \(1 ms\) after its skipped start-up \(tuning\.skip_s = 0\.5 s\)"),
    ("tune-window-skip-leaves-half-a-period", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\nhorizon = \"windows\"\nwindow_s = 0.5005\nobjective = \"nominal\"\n"}, 2,
     r"tuning\.window_s: a window of 0\.5005 s leaves less than one control period"),
]
TOGETHER = [
    ("show-rk4-with-the-sampled-friction", SHOW, {"c.toml": "[plant]\nintegrator = \"rk4\"\n"}, 2,
     r"plant\.integrator: 'rk4' does not run with sticking friction .*montecarlo\.plant\.friction, true by default"),
    ("tune-rk4-with-the-sampled-friction", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nintegrator = \"rk4\"\n"}, 2, r"plant\.integrator: 'rk4' does not run with sticking friction"),
    ("mc-rk4-with-the-sampled-friction", ["montecarlo", "--config", "{d}/c.toml", "--n", "4"], {"c.toml": "[plant]\nintegrator = \"rk4\"\nfriction_model = \"stick\"\n"}, 2, r"'rk4' does not run with sticking friction"),
    ("show-dither-above-nyquist", SHOW, {"c.toml": "[plant]\nsubsteps = 4\ndither_mA = 0.3\ndither_hz = 2500.0\n"}, 2,
     r"plant\.dither_hz: 2500 Hz is not below the substeps' Nyquist frequency substeps/\(2 controller\.L\) = 2000 Hz \(plant\.substeps = 4\); raise plant\.substeps to at least 6"),
    ("id-dither-above-nyquist", ID + ["--config", "{d}/c.toml"], {"c.toml": "[plant]\ndither_mA = 0.3\ndither_hz = 700.0\n", "l.csv": _log()}, 2, r"plant\.dither_hz: 700 Hz is not below"),
    ("id-dither-not-replayed", ID + ["--config", "{d}/c.toml"], {"c.toml": "[plant]\nsubsteps = 10\ndither_mA = 0.3\ndither_hz = 200.0\n", "l.csv": _log()}, 2,
     r"plant\.dither_mA: 0\.3 mA of dither is not replayed by identify"),
    ("sim-gains-of-another-period", ["simulate", "--gains", "{d}/g.json"], {"g.json": _gains(L=0.002)}, 2,
     r"--gains: .*g\.json: L = 0\.002 s, but the config's controller\.L is 0\.001 s: these gains were made for another control period"),
    ("stab-gains-of-another-period", ["stability", "--gains", "{d}/g.json", "--config", "{d}/c.toml"], {"g.json": _gains(L=0.001), "c.toml": "[controller]\nL = 0.0005\n"}, 2, r"L = 0\.001 s, but the config's controller\.L is 0\.0005 s"),
    ("mc-compare-joints-reversed", ["montecarlo", "--compare", "{d}/g.json"], {"g.json": _gains(L=0.001, joints=JOINTS[::-1])}, 2,
     r"--compare: .*g\.json: joints\[0\] is 'j6_tool_roll', the arm's joint 1 is 'j1_base_yaw': these gains were made for another arm or joint order"),
    ("sim-gains-of-another-arm", ["simulate", "--gains", "{d}/g.json"], {"g.json": _gains(joints=["base", "shoulder", "elbow", "w1", "w2", "w3"])}, 2, r"joints\[0\] is 'base'"),
    ("sim-gains-joints-a-string", ["simulate", "--gains", "{d}/g.json"], {"g.json": _gains(joints="j1_base_yaw")}, 2, r"g\.json: joints must be a list of joint names"),
    ("sim-gains-one-joint-missing", ["simulate", "--gains", "{d}/g.json"], {"g.json": _gains(joints=JOINTS[:5])}, 2, r"joints\[5\] is '\(none\)', the arm's joint 6 is 'j6_tool_roll'"),
    ("show-sampled-dead-band-beyond-the-class", SHOW, _params("dead_zone", "1.2"), 2,
     r"montecarlo\.params\.dead_zone\.high: a factor of 2\.5 \(the default\) on the arm's dead_zone draws up to 0\.3 times the valve's rated current.*a factor of at most 2\.08 on this arm"),
    ("mc-sampled-dead-band-beyond-the-class", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\ndead_zone = {dist = \"uniform\", low = 0.0, high = 20.0, per_joint = true}\n[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_key("dead_zone", "0.2")}, 2,
     r"montecarlo\.params\.dead_zone\.high: a factor of 20 on the arm's dead_zone draws up to 0\.4 times"),
    ("show-robust-window-under-skip", SHOW, {"c.toml": "[tuning]\nskip_s = 2.5\n"}, 2, r"tuning\.robust\.window_s: a window of 2 s leaves less"),
]


def _results_doc(prov=True, **values):
    doc = {"periods": 100, "diverged": False, "errors_mm": {"rms": {"x": 0.1, "y": 0.2, "z": 0.3}}, **values}
    if prov:
        doc["provenance"] = {"command": "hydrojax simulate", "commit": "abc", "dirty": False, "cpu": "cpu", "cores": 2,
                             "date": "2026-01-01T00:00:00Z"}
    return doc


MC = lambda rms, mx: {"gain_sets": {"default": {"per_plant": {"rms_mm": rms, "max_mm": mx}}}}  # noqa: E731
RES = ["results", "--from", "{d}/r", "--docs", "{d}/docs"]
PLAUS = ["studies.plausibility", "--from", "{d}/m.json"]
LAB = [
    ("results-only-a-partial-provenance", RES, {"r/simulate/results.json": {"periods": 3, "provenance": {"command": "x"}}}, 2,
     r"^python -m experiments\.results: --from .*/r: no results JSON with a provenance block"),
    ("results-a-list", RES, {"r/simulate/results.json": [1, 2, 3]}, 2, r"no results JSON with a provenance block"),
    ("results-docs-under-a-file", ["results", "--from", "{d}/r", "--docs", "{d}/f/docs"], {"r/simulate/results.json": _results_doc(), "f": "not a folder"}, 2,
     r"^python -m experiments\.results: --docs .*/f/docs: cannot create the folder"),
    ("results-from-a-file", ["results", "--from", "{d}/f", "--docs", "{d}/docs"], {"f": "x"}, 2, r"--from .*/f: exists and is not a folder"),
    ("results-not-utf8", RES, {"r/simulate/results.json": b"{\"a\": \"\xff\"}"}, 2, r"no results JSON with a provenance block"),
    ("plaus-a-list", PLAUS, {"m.json": [1, 2]}, 2, r"^python -m experiments\.studies\.plausibility: --from .*m\.json: no gain_sets: not the results\.json of hydrojax montecarlo"),
    ("plaus-a-stability-report", PLAUS, {"m.json": {"rho_max": 0.99, "stable": True}}, 2, r"no gain_sets"),
    ("plaus-rows-of-two", PLAUS, {"m.json": MC([[0.1, 0.2]], [[1, 2]])}, 2, r"gain_sets\.default\.per_plant\.rms_mm: expected one \[x, y, z\] row of numbers"),
    ("plaus-strings", PLAUS, {"m.json": MC([["a", "b", "c"]], [[1, 2, 3]])}, 2, r"per_plant\.rms_mm: expected one \[x, y, z\] row"),
    ("plaus-booleans", PLAUS, {"m.json": MC([[0.1, 0.2, 0.3]], [[True, 2, 3]])}, 2, r"per_plant\.max_mm: expected"),
    ("plaus-every-plant-diverged", PLAUS, {"m.json": MC([[None, None, None]] * 3, [[None, None, None]] * 3)}, 2, r"gain set 'default' has no plant with finite errors \(3 plants"),
    ("plaus-no-plant", PLAUS, {"m.json": MC([], [])}, 2, r"no plant with finite errors \(0 plants"),
    ("plaus-rows-disagree", PLAUS, {"m.json": MC([[0.1, 0.2, 0.3]] * 2, [[1, 2, 3]])}, 2, r"2 rms_mm rows but 1 max_mm rows"),
    ("plaus-not-json", PLAUS, {"m.json": "gain_sets = 1\n"}, 2, r"--from .*m\.json: not a readable JSON file"),
    ("plaus-a-folder", ["studies.plausibility", "--from", "{d}/m"], {"m/x": "1"}, 2, r"--from .*/m: not a readable JSON file"),
    ("plaus-missing", PLAUS, {}, 2, r"--from .*m\.json: file not found"),
]
KINDS = {"units and ranges": UNITS, "options together": TOGETHER, "lab tools": LAB}
test_every_class_has_cases, test_refused_with_one_clear_line = refusal_tests(KINDS, least=12)


@pytest.mark.parametrize("toml", [
    "[plant]\nintegrator = \"rk4\"\n[montecarlo.plant]\nfriction = false\n",  # the sampled plants without friction
    "[plant]\nintegrator = \"rk4\"\nfriction_model = \"smooth\"\n",  # the smooth model runs with rk4
    "[plant]\nsubsteps = 1000\n",  # 1 µs: the finest plant step taken
    "[plant]\nsubsteps = 10\ndither_mA = 2.5\ndither_hz = 4999.0\n",  # at the class's edge, below Nyquist
    "[tuning]\nobjective = \"nominal\"\nskip_s = 2.5\n",  # the robust windows unused
], ids=["rk4-no-sampled-friction", "rk4-smooth-friction", "substeps-1us", "dither-at-the-edges", "robust-window-unused"])
def test_what_the_checks_leave_alone_config_show_prints(toml, tmp_path, capsys):
    (tmp_path / "c.toml").write_text(toml)
    rc = cli.main(["config", "show", "--config", str(tmp_path / "c.toml")])
    got = capsys.readouterr()
    assert rc == 0, got.err
    assert "[plant]" in got.out


def test_config_show_refuses_what_the_commands_refuse(tmp_path, capsys):
    """Each config of the classes above that a command refuses, ``config show`` refuses with the same
    reason (identify's own refusal of a dither aside: simulate runs one)."""
    for _, argv, files, _, _ in UNITS + TOGETHER:
        if "--config" not in argv or argv[0] in ("config", "identify") or {"--gains", "--compare"} & set(argv):
            continue
        rc, got = run_program(tmp_path, capsys, argv, files)
        shown, got_show = run_program(tmp_path, capsys, SHOW, files)
        assert shown == rc == 2, (argv, got.err, got_show.err)
        cmd_reason, show_reason = (x.err.strip().splitlines()[-1].split(": ", 1)[1] for x in (got, got_show))
        assert show_reason == cmd_reason, (argv, got.err, got_show.err)


def test_a_log_clock_that_does_not_start_at_0_reads_as_one_that_does(tmp_path):
    from hydrojax.io import runlog

    for name, t0 in (("a", "0"), ("b", "1766384000.000"), ("c", "86400.5")):
        (tmp_path / f"{name}.csv").write_bytes(_log(t0=t0, P=HELD))
    a, b, c = (runlog.read_log(tmp_path / f"{x}.csv", 6) for x in "abc")
    for other in (b, c):
        np.testing.assert_array_equal(other.t, a.t)  # exact: timed from the first row in decimals
        np.testing.assert_array_equal(other.P_L, a.P_L)
    assert a.L == 1e-3 or abs(a.L - 1e-3) < 1e-15


def test_gains_as_the_commands_write_them_load_for_their_own_run(tmp_path):
    from experiments.runtime import gains_io
    from hydrojax.controllers import Gains

    g = Gains(*(jax.numpy.asarray(GAINS[k]) for k in ("m_bar", "zeta", "omega_n")))
    gains_io.save_gains(tmp_path / "g.json", g, 1e-3, joint_names=JOINTS)
    back = gains_io.load_gains(tmp_path / "g.json", 6, 1e-3, joint_names=JOINTS)
    np.testing.assert_array_equal(np.asarray(back.omega_n), GAINS["omega_n"])
    with pytest.raises(ValueError, match=r"joints\[1\] is 'j2_lift', the arm's joint 2 is 'j3_shoulder_pitch'"):
        gains_io.load_gains(tmp_path / "g.json", 6, 1e-3, joint_names=[JOINTS[0], *JOINTS[2:], JOINTS[1]])


def test_results_lists_a_partial_file_and_formats_a_foreign_value(tmp_path, capsys):
    write_files(tmp_path, {"r/simulate/results.json": _results_doc(periods=12.5),
                           "r/stability/stability.json": {"stable": True, "provenance": {"command": "x", "date": "d"}}})
    from experiments import results

    rc = session.run_main("python -m experiments.results", results.main, ["--from", str(tmp_path / "r"), "--docs", str(tmp_path / "docs")])
    assert rc == 0, capsys.readouterr().err
    md = (tmp_path / "docs" / "results.md").read_text()
    assert "| periods simulated (control period L_s [s] in the same JSON) | 12.5 |" in md
    assert re.search(r"`stability`: .*stability\.json: incomplete provenance block \(no commit, dirty, cpu, cores\)", md), md


def test_results_run_exits_1_when_a_command_it_ran_failed(tmp_path, capsys, monkeypatch):
    from experiments import results

    statuses = {}

    def run_sources(root, names, say=print):
        statuses.update({n: 2 for n in names})
        return dict(statuses)

    monkeypatch.setattr(results, "run_sources", run_sources)
    argv = ["--run", "--from", str(tmp_path / "r"), "--docs", str(tmp_path / "docs")]
    rc = session.run_main("python -m experiments.results", results.main, argv)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and "every command run failed (simulate: exit 2, validate: exit 2" in last, last
    write_files(tmp_path, {"r/simulate/results.json": _results_doc()})  # an earlier run's results
    rc = session.run_main("python -m experiments.results", results.main, argv)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 1 and re.search(r"\d+ of the commands run failed \(simulate: exit 2", last), last
    assert (tmp_path / "docs" / "results.md").exists()


# --- one verdict ---------------------------------------------------------------------------------

L = 1e-3
RES_COUNT = 2.4e-5  # [rad] one encoder count
THR = 5 * RES_COUNT  # metrics.CYCLE_COUNTS counts


def _verdict(e, saturated=0):
    from hydrojax.analysis import metrics

    e = jax.numpy.asarray(e)
    thr = jax.numpy.full(e.shape[1], THR)
    st = metrics._cycles_of(thr, e, L)
    return metrics.cycle_verdict(st, e.shape[0], L, threshold=thr, diverged=False, diverged_by=None, e_guard=0.2, saturated=saturated)


def _sine(amp_of_t, hz=0.8, seconds=30.0):
    t = np.arange(int(seconds / L)) * L
    return (amp_of_t(t) * np.sin(2 * np.pi * hz * t))[:, None]


@pytest.mark.parametrize("case,amp,saturated,verdict,words", [
    ("small-and-doubling", lambda t: 3 * THR * 2 ** ((t - 15) / 10), 0, "diverged", "still growing on J1"),
    ("large-and-tripling", lambda t: 0.002 * 3 ** (t / 10), 0, "diverged", "still growing"),
    ("grows-by-half", lambda t: 10 * THR * 1.5 ** (t / 10), 0, "limit cycle", "bounded oscillation"),
    ("decays", lambda t: 40 * THR * 0.5 ** (t / 10), 0, "limit cycle", "bounded"),
    ("bounded-but-saturated-most-of-the-run", lambda t: 20 * THR + 0 * t, 18_000, "diverged", "current limit in 60% of the periods"),
    ("bounded-saturated-a-third", lambda t: 20 * THR + 0 * t, 10_000, "limit cycle", "bounded"),
    ("still-but-saturated-throughout", lambda t: 0 * t, 30_000, "diverged", "held by the saturation"),
], ids=lambda x: x if isinstance(x, str) else "")
def test_verdict_a_growing_or_saturated_loop_is_not_bounded(case, amp, saturated, verdict, words):
    v = _verdict(_sine(amp), saturated)
    assert v["verdict"] == verdict and words in (v["reason"] or ""), v


def test_verdict_of_a_stored_run_counts_its_saturated_periods():
    """``metrics.cycles`` (simulate, tune) passes the run's saturated periods to the one rule, as the
    Monte Carlo does per plant (tuning.montecarlo.evaluate)."""
    from types import SimpleNamespace

    from hydrojax.analysis import metrics

    K, n = 3000, 2
    q_d = np.zeros((K + 1, n))
    sat = np.zeros((K, n), bool)
    sat[: 2 * K // 3, 1] = True  # one valve at its limit two thirds of the run
    traj = SimpleNamespace(q=jax.numpy.zeros((K, n)), saturated=sat, diverged=False, tripped=None)
    model = SimpleNamespace(nl=SimpleNamespace(encoder_res=jax.numpy.full(n, RES_COUNT)),
                            body=SimpleNamespace(joint_names=("a", "b")))
    v = metrics.cycles(model, traj, q_d, SimpleNamespace(L=L, e_guard=0.2))
    assert v["verdict"] == "diverged" and "67% of the periods" in v["reason"], v


# --- the outputs the docs promise ----------------------------------------------------------------

def _documented_outputs() -> dict:
    """command → the files usage.md's table of commands says it writes to --out."""
    out = {}
    for line in (ROOT / "docs" / "usage.md").read_text().splitlines():
        m = re.match(r"\| `hydrojax (\w+)[^`]*` \|.*\| ([^|]+) \|$", line)
        if m and m.group(1) != "config":
            out[m.group(1)] = re.findall(r"`([\w.]+\.(?:json|png|npz|toml|csv))`", m.group(2))
    return out


def test_outputs_every_documented_file_is_written_by_its_command():
    """Each file the docs list for a command is named where that command writes (its module)."""
    docs = _documented_outputs()
    assert set(docs) == set(cli.COMMANDS) - {"config"}, docs
    for command, files in docs.items():
        assert files, command
        src = (ROOT / (cli.COMMANDS[command][0].replace(".", "/") + ".py")).read_text()
        # a name the command takes from a library module's constant (identify writes
        # tuning.posterior.FILE, the one name tune reads) counts where that module defines it
        for pkg, names in re.findall(r"from (tuning|experiments|hydrojax) import ([\w, ]+)", src):
            for mod in (x.strip() for x in names.split(",")):
                f = ROOT / pkg / f"{mod}.py"
                if f.is_file() and f"{mod}.FILE" in src:
                    src += f.read_text()
        for name in files:
            assert f'"{name}"' in src or f"'{name}'" in src, f"{command}: {name} is in the docs, not written by {command}"


@pytest.mark.slow
@pytest.mark.parametrize("command,flags", [("stability", ["--points", "4", "--hunting-points", "0"]),
                                           ("simulate", ["--horizon", "0.1"])])
def test_outputs_a_command_writes_what_the_docs_list(command, flags, tmp_path, capsys):
    (tmp_path / "c.toml").write_text("[task]\nrevolutions = 0.002\nramp = 0.05\n")
    rc = cli.main([command, "--config", str(tmp_path / "c.toml"), *flags, "--out", str(tmp_path / "o")])
    assert rc in (0, 3), capsys.readouterr().err
    for name in _documented_outputs()[command]:
        assert (tmp_path / "o" / name).stat().st_size > 0, name
        if name.endswith(".json"):
            json.loads((tmp_path / "o" / name).read_text())
