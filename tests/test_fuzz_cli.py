"""Bad inputs to every command, run in-process through ``experiments.commands.cli.main``.

Each case of ``CASES`` writes its files into a fresh folder, runs one command line and checks: the
exit code, one line on stderr of the form ``hydrojax <command>: ...`` that names the offending
file, key or flag, and no traceback. Almost every case fails before anything is compiled (the
checks run before the computation); the few that reach JAX use short horizons.

Then: a diverged rollout writes strict JSON and exits 3, and random valid configs (short circles,
a handful of seeds) give outputs without a non-finite number.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from cases import keep_float64, write_files  # noqa: F401 (keep_float64: a fixture)

from experiments.commands import cli
from experiments.runtime.files import LOCK_NAME, NON_FINITE_KEY

pytestmark = pytest.mark.slow  # the commands end to end, in-process: bad inputs, Ctrl-C, diverged runs

SHORT = "[task]\nrevolutions = 0.002\nramp = 0.05\n"  # ~0.06 s of the circle
ARM_TOML = (Path(__file__).resolve().parents[1] / "hydrojax" / "arms" / "hydraulic_arm.toml").read_text()
GOOD_GAINS = {"m_bar": [0.0032, 0.0128, 0.0032, 0.0032, 0.0008, 0.0016], "zeta": [1.0] * 6, "omega_n": [20.0] * 6}


def _arm_toml(old: str, new: str) -> str:
    assert old in ARM_TOML, old
    return ARM_TOML.replace(old, new, 1)


def _ckpt_foreign(d):
    """A readable checkpoint of another run (another config)."""
    arrays = {"theta.m_bar": np.zeros(6), "state.json": np.frombuffer(json.dumps({"meta": {"config_sha": "0" * 16}}).encode(), np.uint8)}
    np.savez(d / "o" / "checkpoint.npz", **arrays)


def _ckpt_truncated(d):
    _ckpt_foreign(d)
    p = d / "o" / "checkpoint.npz"
    p.write_bytes(p.read_bytes()[:200])


def _lock_live(d):
    (d / "o" / LOCK_NAME).write_text(json.dumps({"pid": os.getpid(), "host": os.uname().nodename, "command": "tune",
                                                "started": "now"}))


# (id, command line, files {name: text | bytes | dict (JSON)}, setup(folder) or None, exit code, regex on stderr)
# In the command line, {d} is the case's folder. --out defaults to {d}/o (created empty).
CASES = [
    # --- the command line itself
    ("cli-unknown-command", ["simulatee"], {}, None, 2, r"unknown command 'simulatee'"),
    ("sim-unknown-flag", ["simulate", "--bogus"], {}, None, 2, r"unrecognized arguments: --bogus"),
    ("sim-flag-missing-value", ["simulate", "--config"], {}, None, 2, r"--config"),
    # --- simulate: the config file
    ("sim-config-missing", ["simulate", "--config", "{d}/nope.toml"], {}, None, 2, r"config file not found: .*nope\.toml"),
    ("sim-config-folder", ["simulate", "--config", "{d}"], {}, None, 2, r"is a folder"),
    ("sim-config-not-toml", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task\nradius = "}, None, 2, r"c\.toml: not valid TOML"),
    ("sim-config-binary", ["simulate", "--config", "{d}/c.toml"], {"c.toml": b"\xff\xfe\x00\x81garbage"}, None, 2, r"c\.toml: not valid TOML"),
    ("sim-unknown-key", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nradiuss = 0.3\n"}, None, 2, r"c\.toml: task\.radiuss: unknown key"),
    ("sim-unknown-section", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[tsk]\nradius = 0.3\n"}, None, 2, r"tsk: unknown key"),
    ("sim-wrong-type", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nradius = \"big\"\n"}, None, 2, r"task\.radius: expected float"),
    ("sim-radius-negative", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nradius = -0.3\n"}, None, 2, r"task\.radius: must be > 0"),
    ("sim-speed-zero", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nspeed = 0.0\n"}, None, 2, r"task\.speed: must be > 0"),
    ("sim-speed-inf", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nspeed = inf\n"}, None, 2, r"task\.speed: must be finite"),
    ("sim-L-zero", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nL = 0.0\n"}, None, 2, r"controller\.L: must be > 0"),
    ("sim-gain-not-number", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nm_bar = [\"a\", 1.0]\n"}, None, 2, r"controller\.m_bar\[0\]: expected a number"),
    ("sim-gain-nested", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nzeta = [[1.0, 2.0]]\n"}, None, 2, r"controller\.zeta\[0\]: expected a number"),
    ("sim-gain-count", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nm_bar = [0.003, 0.01]\n"}, None, 2, r"controller\.m_bar: expected 1 or 6 values"),
    ("sim-gain-negative", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nzeta = -1.0\n"}, None, 2, r"controller\.zeta"),
    ("sim-controller-kind", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nkind = \"lqr\"\n"}, None, 2, r"controller\.kind"),
    ("sim-plant-flow", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nflow = \"quadratic\"\n"}, None, 2, r"plant\.flow"),
    ("sim-plant-integrator", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nintegrator = \"euler\"\n"}, None, 2, r"plant\.integrator"),
    ("sim-substeps-zero", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nsubsteps = 0\n"}, None, 2, r"plant\.substeps"),
    ("sim-flag-not-bool", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nspool_lag = 1\n"}, None, 2, r"plant\.spool_lag: expected bool"),
    ("sim-payload-negative", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\npayload = -5.0\n"}, None, 2, r"arm\.payload: must be a finite number >= 0 kg"),
    ("sim-payload-nan", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\npayload = nan\n"}, None, 2, r"arm\.payload: must be finite"),
    ("sim-centre-short", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\ncentre = [1.0, 2.0]\n"}, None, 2, r"task\.centre"),
    ("sim-centre-string", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\ncentre = [1.0, \"x\", 2.0]\n"}, None, 2, r"task\.centre\[1\]"),
    ("sim-plane-flat", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nplane = [1.0, 0.0, 0.0]\n"}, None, 2, r"task\.plane\[0\]: expected a list"),
    ("sim-task-too-long", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[task]\nrevolutions = 1e7\n"}, None, 2, r"task \(.*control periods.*needs about .* more than"),
    ("sim-task-L-tiny", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nL = 1e-12\n"}, None, 2, r"needs about .*controller\.L"),
    # --- simulate: the arm files
    ("sim-urdf-missing", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nurdf = \"{d}/no.urdf\"\n"}, None, 2, r"arm\.urdf: .*no\.urdf"),
    ("sim-urdf-not-xml", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nurdf = \"{d}/a.urdf\"\n", "a.urdf": "<robot name='x'><link"}, None, 2, r"arm\.urdf: .*a\.urdf: not well-formed XML"),
    ("sim-params-missing", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/no.toml\"\n"}, None, 2, r"arm\.params .*no\.toml"),
    ("sim-params-not-toml", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": "[supply\n"}, None, 2, r"arm\.params .*p\.toml: not valid TOML"),
    ("sim-params-key-missing", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": "[supply]\nrho = 870.0\n"}, None, 2, r"\[supply\] P_s: missing"),
    ("sim-params-payload-nan", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_toml("p = [0.0, 0.0, 0.1]", "p = [nan, 0.0, 0.1]")}, None, 2, r"\[payload\] p: expected 3 finite numbers"),
    ("sim-params-payload-short", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_toml("p = [0.0, 0.0, 0.1]", "p = [0.0, 0.1]")}, None, 2, r"\[payload\] p"),
    # --- simulate: gains file, output folder
    ("sim-gains-missing", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT}, None, 2, r"--gains: gains file not found"),
    ("sim-gains-not-json", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT, "g.json": "{m_bar: 1"}, None, 2, r"--gains: .*g\.json: not valid JSON"),
    ("sim-gains-list", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT, "g.json": [1, 2, 3]}, None, 2, r"--gains: .*expected a JSON object"),
    ("sim-gains-shape", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT, "g.json": {**GOOD_GAINS, "zeta": [1.0, 1.0, 1.0]}}, None, 2, r"--gains: .*zeta must have 6 values"),
    ("sim-gains-string", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT, "g.json": {**GOOD_GAINS, "m_bar": ["a"] * 6}}, None, 2, r"--gains: .*m_bar must be a list of 6 numbers"),
    ("sim-gains-negative", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT, "g.json": {**GOOD_GAINS, "omega_n": [-20.0] * 6}}, None, 2, r"--gains: .*omega_n"),
    ("sim-gains-key-missing", ["simulate", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT, "g.json": {"m_bar": GOOD_GAINS["m_bar"]}}, None, 2, r"--gains: .*missing key 'zeta'"),
    ("sim-out-is-file", ["simulate", "--config", "{d}/c.toml", "--out", "{d}/f"], {"c.toml": SHORT, "f": "x"}, None, 2, r"--out .*f: exists and is not a folder"),
    ("sim-out-under-file", ["simulate", "--config", "{d}/c.toml", "--out", "{d}/f/sub"], {"c.toml": SHORT, "f": "x"}, None, 2, r"--out .*f/sub: cannot create the folder"),
    ("sim-out-locked", ["simulate", "--config", "{d}/c.toml"], {"c.toml": SHORT}, _lock_live, 2, r"--out .*: in use by another run \(hydrojax tune"),
    # --- tune
    ("tune-iterations-negative", ["tune", "--iterations", "-1"], {}, None, 2, r"--iterations \(tuning\.iterations\): must be >= 0"),
    ("tune-iterations-text", ["tune", "--iterations", "ten"], {}, None, 2, r"argument --iterations: invalid int value"),
    ("tune-config-missing", ["tune", "--config", "{d}/nope.toml"], {}, None, 2, r"config file not found"),
    ("tune-lr-zero", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\nlr = 0.0\n"}, None, 2, r"tuning\.lr: must be > 0"),
    ("tune-horizon", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\nhorizon = \"half\"\n"}, None, 2, r"tuning\.horizon"),
    ("tune-mode", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\nmode = \"both\"\n"}, None, 2, r"tuning\.mode"),
    ("tune-bounds-crossed", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning.lo]\nzeta = [2.0]\n[tuning.hi]\nzeta = [1.0]\n"}, None, 2, r"tuning\.lo\.zeta > tuning\.hi\.zeta"),
    ("tune-bounds-string", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning.lo]\nzeta = [\"low\"]\n"}, None, 2, r"tuning\.lo\.zeta\[0\]: expected a number"),
    ("tune-weights-rms", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning.weights]\nrms = [1.0, 2.0]\n"}, None, 2, r"tuning\.weights\.rms"),
    ("tune-skip-long", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\nskip_s = 5.0\nwindow_s = 4.0\n"}, None, 2, r"tuning\.skip_s: must be <"),
    ("tune-bound-factor", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\nbound_factor = 1.0\n"}, None, 2, r"tuning\.bound_factor"),
    ("tune-patience-zero", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[tuning]\npatience = 0\n"}, None, 2, r"tuning\.patience"),
    ("tune-urdf-missing", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nurdf = \"{d}/no.urdf\"\n"}, None, 2, r"arm\.urdf: .*no\.urdf"),
    ("tune-params-not-toml", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": "= = ="}, None, 2, r"arm\.params .*not valid TOML"),
    ("tune-params-item-string", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_toml("eta = [", "eta = [\"x\", ")}, None, 2, r"arm\.params .*\[actuators\] eta: expected a number"),
    ("sim-params-item-bool", ["simulate", "--config", "{d}/c.toml"], {"c.toml": "[arm]\nparams = \"{d}/p.toml\"\n", "p.toml": _arm_toml("eta = [", "eta = [true, ")}, None, 2, r"\[actuators\] eta: expected a number"),
    ("tune-gain-string", ["tune", "--config", "{d}/c.toml"], {"c.toml": "[controller]\nomega_n = [\"fast\"]\n"}, None, 2, r"controller\.omega_n\[0\]"),
    ("tune-resume-truncated", ["tune", "--config", "{d}/c.toml", "--resume"], {"c.toml": SHORT}, _ckpt_truncated, 2, r"--resume: .*checkpoint\.npz: not a readable checkpoint"),
    ("tune-resume-garbage", ["tune", "--config", "{d}/c.toml", "--resume"], {"c.toml": SHORT, "o/checkpoint.npz": "not a zip"}, None, 2, r"--resume: .*not a readable checkpoint"),
    ("tune-resume-foreign", ["tune", "--config", "{d}/c.toml", "--resume"], {"c.toml": SHORT}, _ckpt_foreign, 2, r"--resume: .*written by a run with another config"),
    ("tune-out-is-file", ["tune", "--out", "{d}/f"], {"f": ""}, None, 2, r"--out .*exists and is not a folder"),
    ("tune-out-locked", ["tune", "--config", "{d}/c.toml"], {"c.toml": SHORT}, _lock_live, 2, r"--out .*in use by another run"),
    # --- montecarlo: flags
    ("mc-n-zero", ["montecarlo", "--n", "0"], {}, None, 2, r"--n \(montecarlo\.n\): must be >= 1"),
    ("mc-n-negative", ["montecarlo", "--n", "-5"], {}, None, 2, r"--n \(montecarlo\.n\)"),
    ("mc-n-text", ["montecarlo", "--n", "many"], {}, None, 2, r"argument --n: invalid int value"),
    ("mc-chunk-zero", ["montecarlo", "--chunk", "0"], {}, None, 2, r"--chunk \(montecarlo\.chunk\): must be >= 1"),
    ("mc-horizon-inf", ["montecarlo", "--horizon", "inf"], {}, None, 2, r"--horizon \(montecarlo\.horizon\): must be finite"),
    ("mc-horizon-nan", ["montecarlo", "--horizon", "nan"], {}, None, 2, r"--horizon \(montecarlo\.horizon\): must be finite"),
    ("mc-horizon-negative", ["montecarlo", "--horizon", "-1"], {}, None, 2, r"--horizon \(montecarlo\.horizon\): must be >= 0"),
    ("mc-seed-negative", ["montecarlo", "--seed", "-1"], {}, None, 2, r"--seed \(montecarlo\.seed\): must be >= 0"),
    ("mc-devices-negative", ["montecarlo", "--devices", "-1"], {}, None, 2, r"--devices: must be an integer >= 1"),
    ("mc-coordinator-alone", ["montecarlo", "--coordinator", "127.0.0.1:1234"], {}, None, 2, r"--coordinator: only with --distributed"),
    ("mc-coordinator-no-port", ["montecarlo", "--distributed", "--coordinator", "host0"], {}, None, 2, r"--coordinator: must be HOST:PORT"),
    ("mc-process-id-too-big", ["montecarlo", "--distributed", "--coordinator", "127.0.0.1:1234", "--num-processes", "2",
                               "--process-id", "2"], {}, None, 2, r"--process-id: must be an integer >= 0 and below --num-processes"),
    ("mc-devices-too-many", ["montecarlo", "--devices", "999"], {}, None, 2, r"--devices: 999 asked for"),
    ("mc-host-devices-zero", ["montecarlo", "--host-devices", "0"], {}, None, 2, r"--host-devices: must be an integer >= 1"),
    ("mc-tune-removed", ["montecarlo", "--tune", "robust"], {}, None, 2, r"unrecognized arguments: --tune robust"),
    ("mc-n-huge", ["montecarlo", "--n", "2000000000", "--horizon", "0.01"], {"c.toml": SHORT}, None, 2, r"montecarlo\.n \(2,000,000,000 plants\): needs about"),
    ("mc-no-gain-set", ["montecarlo", "--no-default", "--config", "{d}/c.toml", "--horizon", "0.01"], {"c.toml": SHORT}, None, 2, r"--no-default: no gain set"),
    ("mc-gains-missing", ["montecarlo", "--config", "{d}/c.toml", "--gains", "{d}/g.json"], {"c.toml": SHORT}, None, 2, r"--gains: gains file not found"),
    ("mc-compare-shape", ["montecarlo", "--config", "{d}/c.toml", "--compare", "{d}/g.json"], {"c.toml": SHORT, "g.json": {**GOOD_GAINS, "m_bar": [0.003]}}, None, 2, r"--compare: .*m_bar must have 6 values"),
    ("mc-out-is-file", ["montecarlo", "--config", "{d}/c.toml", "--out", "{d}/f"], {"c.toml": SHORT, "f": ""}, None, 2, r"--out .*exists and is not a folder"),
    # --- montecarlo: the uncertainty spec
    ("mc-truncnormal-mean-outside", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nP_s = {dist = \"truncnormal\", mean = 3.0, std = 0.05, low = 0.85, high = 1.1}\n"}, None, 2, r"montecarlo\.params\.P_s\.mean: must lie inside \[low, high\]"),
    ("mc-factor-in-bar", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nP_s = {dist = \"uniform\", low = 180.0, high = 210.0}\n"}, None, 2, r"montecarlo\.params\.P_s\.high: 210 is a factor .*unit slip"),
    ("mc-factor-in-pa", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nbeta_e = {dist = \"lognormal\", scale = 0.3, median = 1e9}\n"}, None, 2, r"montecarlo\.params\.beta_e\.median: 1e\+09 is a factor"),
    ("mc-payload-grams", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\npayload = {dist = \"uniform\", low = 0.0, high = 250000.0}\n"}, None, 2, r"montecarlo\.params\.payload\.high: .*unit slip"),
    ("mc-lognormal-scale", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nV_t = {dist = \"lognormal\", scale = 15.0}\n"}, None, 2, r"montecarlo\.params\.V_t\.scale"),
    ("mc-unknown-param", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\ntemperature = {dist = \"none\"}\n"}, None, 2, r"montecarlo\.params\.temperature: unknown uncertain parameter"),
    ("mc-unknown-dist", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nV_t = {dist = \"gauss\"}\n"}, None, 2, r"montecarlo\.params\.V_t\.dist"),
    ("mc-uniform-crossed", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nV_t = {dist = \"uniform\", low = 1.2, high = 0.8}\n"}, None, 2, r"montecarlo\.params\.V_t\.high: must be >= low"),
    ("mc-per-joint-payload", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\npayload = {dist = \"uniform\", low = 0.0, high = 10.0, per_joint = true}\n"}, None, 2, r"montecarlo\.params\.payload\.per_joint"),
    ("mc-param-string", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.params]\nV_t = {dist = \"uniform\", low = \"a\", high = 1.0}\n"}, None, 2, r"montecarlo\.params\.V_t\.low: expected a finite number"),
    ("mc-dtype", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo]\ndtype = \"float16\"\n"}, None, 2, r"montecarlo\.dtype"),
    ("mc-robust-removed", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.robust]\nalpha = 0.25\n"}, None, 2, r"montecarlo\.robust: unknown key"),
    ("mc-plant-flag", ["montecarlo", "--config", "{d}/c.toml"], {"c.toml": "[montecarlo.plant]\ndead_zone = 1\n"}, None, 2, r"montecarlo\.plant\.dead_zone"),
    # --- validate
    # --- identify
    ("id-no-log", ["identify"], {}, None, 2, r"--log"),
    ("id-log-missing", ["identify", "--log", "{d}/nope.csv"], {}, None, 2, r"nope\.csv"),
    ("id-log-no-columns", ["identify", "--log", "{d}/l.csv"], {"l.csv": "t,x\n0,1\n"}, None, 2, r"l\.csv"),
    ("id-config-missing", ["identify", "--log", "{d}/l.csv", "--config", "{d}/nope.toml"], {"l.csv": "t\n0\n"}, None, 2, r"nope\.toml|l\.csv"),
    # --- excite
    ("ex-duration-zero", ["excite", "--duration", "0"], {}, None, 2, r"--duration: must be > 0"),
    ("ex-band-crossed", ["excite", "--f-min", "2", "--f-max", "1"], {}, None, 2, r"--f-max: must be > 2"),
    ("ex-range-fraction", ["excite", "--range-fraction", "1.5"], {}, None, 2, r"--range-fraction: must be <= 1"),
    ("ex-config-missing", ["excite", "--config", "{d}/nope.toml"], {}, None, 2, r"config file not found: .*nope\.toml"),
    ("ex-joints-and-path", ["excite", "--config", "{d}/c.toml"], {"c.toml": "[task]\njoints = \"j.csv\"\npath = \"p.csv\"\n"},
     None, 2, r"task\.joints: give joint references or a tool path"),
    # --- stability
    ("stab-config-missing", ["stability", "--config", "{d}/nope.toml"], {}, None, 2, r"config file not found: .*nope\.toml"),
    ("stab-gains-missing", ["stability", "--gains", "{d}/g.json"], {}, None, 2, r"g\.json"),
    ("stab-gains-not-json", ["stability", "--gains", "{d}/g.json"], {"g.json": "{not json"}, None, 2, r"g\.json"),
    ("stab-points-one", ["stability", "--points", "1"], {}, None, 2, r"--points: must be >= 2"),
    ("stab-hunting-negative", ["stability", "--hunting-points", "-1"], {}, None, 2, r"--hunting-points: must be >= 0"),
    ("stab-bad-plant-key", ["stability", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nrelief = 3\n"}, None, 2, r"plant\.relief"),
    ("val-samples-zero", ["validate", "--samples", "0"], {}, None, 2, r"--samples: must be an integer >= 1"),
    ("val-samples-negative", ["validate", "--samples", "-3"], {}, None, 2, r"--samples"),
    ("val-samples-text", ["validate", "--samples", "x"], {}, None, 2, r"argument --samples: invalid int value"),
    ("val-seed-negative", ["validate", "--seed", "-1"], {}, None, 2, r"--seed: must be >= 0"),
    ("val-payload-negative", ["validate", "--payload", "-1"], {}, None, 2, r"--payload \(arm\.payload\): must be a finite number >= 0 kg"),
    ("val-payload-nan", ["validate", "--payload", "nan"], {}, None, 2, r"--payload \(arm\.payload\): must be finite"),
    ("val-out-is-file", ["validate", "--out", "{d}/f"], {"f": ""}, None, 2, r"--out .*exists and is not a folder"),
    # --- bench
    ("bench-repeat-zero", ["bench", "--repeat", "0"], {}, None, 2, r"--repeat: must be an integer >= 1"),
    ("bench-dtype", ["bench", "--dtype", "float16"], {}, None, 2, r"argument --dtype: invalid choice"),
    ("bench-out-is-file", ["bench", "--short", "--out", "{d}/f"], {"f": ""}, None, 2, r"--out .*exists and is not a folder"),
    ("bench-unknown-flag", ["bench", "--fast"], {}, None, 2, r"unrecognized arguments: --fast"),
    # --- config (prints to stdout: no --out)
    ("config-no-action", ["config"], {}, None, 2, r"required: action"),
    ("config-bad-action", ["config", "print"], {}, None, 2, r"invalid choice: 'print'"),
    ("config-file-missing", ["config", "show", "--config", "{d}/nope.toml"], {}, None, 2, r"config file not found: .*nope\.toml"),
    ("config-not-toml", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[plant\n"}, None, 2, r"c\.toml: not valid TOML"),
    ("config-unknown-key", ["config", "show", "--config", "{d}/c.toml"], {"c.toml": "[plant]\nsubstep = 2\n"}, None, 2, r"plant\.substep: unknown key"),
]
NO_OUT = {"config"}  # commands without --out


def _prepare(d, files, setup):
    (d / "o").mkdir()
    write_files(d, files)
    if setup is not None:
        setup(d)


def run_case(tmp_path, capsys, argv, files, setup):
    """(exit code, stderr) of one command line, run in-process."""
    _prepare(tmp_path, files, setup)
    argv = [a.replace("{d}", str(tmp_path)) for a in argv]
    if argv[0] in cli.COMMANDS and argv[0] not in NO_OUT and "--out" not in argv:
        argv += ["--out", str(tmp_path / "o")]
    capsys.readouterr()
    rc = cli.main(argv)
    return rc, capsys.readouterr().err


def test_enough_cases_over_every_command():
    per = {}
    for case in CASES:
        per[case[1][0]] = per.get(case[1][0], 0) + 1
    assert len(CASES) >= 60
    assert all(per.get(c, 0) >= 4 for c in cli.COMMANDS), per


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_clear_line(case, tmp_path, capsys):
    _, argv, files, setup, code, pattern = case
    rc, err = run_case(tmp_path, capsys, argv, files, setup)
    assert "Traceback" not in err, err
    assert rc == code, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "no message on stderr"
    last = lines[-1]
    cmd = argv[0] if argv[0] in cli.COMMANDS else ""
    assert last.startswith(f"hydrojax {cmd}:" if cmd else "hydrojax:"), last
    assert re.search(pattern, last), f"{pattern!r} not in {last!r}"
    if cmd:  # a refused run leaves no lock behind
        assert not (tmp_path / "o" / LOCK_NAME).exists() or setup is _lock_live


def _strict_load(path):
    def no_constant(name):
        raise AssertionError(f"{path}: {name} in the JSON")

    return json.loads(path.read_text(), parse_constant=no_constant)


def test_diverged_rollout_writes_strict_json_and_exits_3(tmp_path, capsys):
    """m̄ and ω_n about 1000x the defaults destabilise the plant within ~50 ms."""
    (tmp_path / "c.toml").write_text(TASK_80 + "[controller]\nm_bar = 3.0\nomega_n = 20000.0\n")
    rc = cli.main(["simulate", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path), "--no-figures"])
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    res = _strict_load(tmp_path / "results.json")
    assert res["diverged"] is True and rc == 3, (rc, res["diverged"])
    assert res["errors_mm"]["rms"]["x"] is None
    assert "errors_mm.rms.x" in res[NON_FINITE_KEY]
    _strict_load(tmp_path / "gains.json")
    assert not (tmp_path / LOCK_NAME).exists()


def _task_80(speed=5.0, radius=0.3):
    """A circle of 80 control periods (0.06 s swept + half the 0.04 s ramp) at any speed: every
    run of this file shares one compiled rollout."""
    return f"[task]\nradius = {radius:.4f}\nspeed = {speed:.4f}\nrevolutions = {0.06 * speed / 360:.8f}\nramp = 0.04\n"


TASK_80 = _task_80()


def _random_config(rng) -> str:
    payload = rng.uniform(0.0, 250.0)
    scale = rng.uniform(0.7, 1.4, size=6)
    m_bar = [round(float(m * f), 6) for m, f in zip((0.0032, 0.0128, 0.0032, 0.0032, 0.0008, 0.0016), scale)]
    zeta = [round(float(z), 3) for z in rng.uniform(0.8, 1.5, size=6)]
    omega_n = round(float(rng.uniform(12.0, 30.0)), 3)
    return (f"[arm]\npayload = {payload:.3f}\n[controller]\nm_bar = {m_bar}\nzeta = {zeta}\nomega_n = {omega_n}\n"
            + _task_80(rng.uniform(2.0, 8.0), rng.uniform(0.1, 0.3)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_valid_configs_give_no_nan(seed, tmp_path, capsys):
    """Random valid configs (payload, circle radius and speed, gains around the defaults) on a
    short circle: exit 0, strict JSON, and not one non-finite number in results.json or gains.json."""
    rng = np.random.default_rng(seed)
    (tmp_path / "c.toml").write_text(_random_config(rng))
    rc = cli.main(["simulate", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path), "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 0, err
    for name in ("results.json", "gains.json"):
        doc = _strict_load(tmp_path / name)
        assert doc[NON_FINITE_KEY] == [], (name, doc[NON_FINITE_KEY])
    res = _strict_load(tmp_path / "results.json")
    assert all(math.isfinite(res["errors_mm"][s][a]) for s in ("rms", "max") for a in "xyz")


@pytest.mark.slow
def test_random_valid_montecarlo_gives_no_nan(tmp_path, capsys):
    """A small study with random (valid) numbers in every entry of the default uncertainty: every
    per-plant number finite (null only for a diverged plant), the document strict JSON. The
    shapes (150 periods, chunks of 2, the default spec's structure) are those of
    tests/test_montecarlo.py, so the two share one compiled batch."""
    rng = np.random.default_rng(7)
    lo = rng.uniform(0.7, 0.95)
    params = (f"V_t = {{dist = \"uniform\", low = {lo:.3f}, high = {lo + 0.3:.3f}, per_joint = true}}\n"
              f"P_s = {{dist = \"truncnormal\", mean = 1.0, std = {rng.uniform(0.02, 0.1):.3f}, low = 0.8, high = 1.2}}\n"
              f"payload = {{dist = \"uniform\", low = 0.0, high = {rng.uniform(50, 250):.1f}}}\n"
              f"beta_e = {{dist = \"lognormal\", scale = {rng.uniform(0.1, 0.4):.3f}, per_joint = true}}\n")
    (tmp_path / "c.toml").write_text(SHORT + "[montecarlo.params]\n" + params)
    rc = cli.main(["montecarlo", "--config", str(tmp_path / "c.toml"), "--n", "3", "--chunk", "2", "--horizon", "0.15",
                   "--seed", str(int(rng.integers(1000))), "--devices", "1", "--no-figures", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 0, err
    doc = _strict_load(tmp_path / "results.json")
    assert doc["periods"] == 150 and doc[NON_FINITE_KEY] == []
    per = doc["gain_sets"]["default"]["per_plant"]
    assert len(per["rms_mm"]) == 3
    for row, div in zip(per["rms_mm"] + per["max_mm"], per["diverged"] * 2):
        assert div or all(v is not None and math.isfinite(v) for v in row)


def test_ctrl_c_in_montecarlo_keeps_the_finished_plants(tmp_path, capsys, monkeypatch):
    """Ctrl-C after the first chunk: exit 130, results.json (strict) with the plants done."""
    import signal

    from tuning import montecarlo as mc

    real = mc.evaluate

    def evaluate(*a, progress=None, **kw):
        def interrupting(done, total, dt):
            progress(done, total, dt)
            os.kill(os.getpid(), signal.SIGINT)

        return real(*a, progress=interrupting, **kw)

    monkeypatch.setattr(mc, "evaluate", evaluate)
    (tmp_path / "c.toml").write_text(SHORT)
    rc = cli.main(["montecarlo", "--config", str(tmp_path / "c.toml"), "--n", "3", "--chunk", "2", "--horizon", "0.15",
                   "--devices", "1", "--no-figures", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert re.search(r"hydrojax montecarlo: interrupted; 2 of 3 plants of gain set 'default' evaluated; partial results",
                     err.strip().splitlines()[-1])
    doc = _strict_load(tmp_path / "results.json")
    assert doc["interrupted"] == {"gain_set": "default", "plants_done": 2, "not_evaluated": [], "during": "evaluation"}
    assert len(doc["gain_sets"]["default"]["per_plant"]["rms_mm"]) == 2
    assert not (tmp_path / LOCK_NAME).exists()
