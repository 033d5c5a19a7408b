"""TOML configs: the built-in defaults, merging a user file over them, and building the objects.

A config error (unknown key, wrong type, non-physical value) is a ``ConfigError`` that names the
key and the reason. Sections: [arm], [plant], [controller], [task], [tuning], [montecarlo].
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np

from experiments.safety import UserError

# Defaults. A value's type is the type the key accepts; a list means "one number or one per joint".
DEFAULTS = {
    "arm": {
        "urdf": "",  # empty: the built-in arm
        "params": "",  # empty: the built-in actuator table
        "payload": 250.0,  # [kg]
    },
    # the realistic nominal plant: the defaults of hydrojax.types.PlantOptions (tests/test_config_schema.py
    # checks that they are equal; written out here so that reading a config does not import JAX)
    "plant": {
        "flow": "nonlinear",
        "spool_lag": True,
        "relief": True,
        "directional_eta": True,
        "quantise": True,
        "encoder_noise": True,
        "noise_seed": 0,
        "dead_zone": False,
        "hysteresis": False,
        "friction": False,
        "integrator": "semi_implicit_euler",
        "substeps": 1,
    },
    "controller": {
        "kind": "tdc",
        "L": 1e-3,  # [s]
        "m_bar": [],  # empty: the arm's [gains] table (built-in: hydrojax/arms/hydraulic_arm.toml)
        "zeta": [],
        "omega_n": [],
        "accel_filter_hz": 0.0,  # [Hz] acceleration low-pass of kind "tdc_accel"; 0: the built-in default
    },
    "task": {
        # a tool path instead of the circle (hydrojax/path.py): a CSV file (t, x, y, z [s, m],
        # optional roll, pitch, yaw [rad]; relative to the config file's folder), or line and arc
        # segments from ``start``; the circle keys below are then unused (ramp and q_nominal are)
        "path": "",
        "segments": [],  # [{line = [x, y, z], speed = v}, {arc = [cx, cy, cz], angle = deg, speed = v}, ...]
        "start": [],  # [m] first point of the segments
        "centre": [],  # empty: the arm's [task] table
        "radius": 0.3,
        "speed": 5.0,  # [deg/s]
        "revolutions": 1.0,
        "ramp": 2.0,  # [s]
        "plane": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        "q_nominal": [],
    },
    "tuning": {  # experiments/tune.py; tuning/ (params, losses, optimise, robust)
        "objective": "robust",  # 'robust': nominal loss + risk over sampled plants + stability margin; 'nominal'
        "method": "lbfgs",  # 'lbfgs' (backtracking L-BFGS, the default) or 'adam'
        "iterations": 60,  # cap on accepted optimiser iterations (the default run converges by ftol at ~33-41)
        "ftol": 2e-3,  # converged: the loss fell by less than ftol (relative) over the last `patience` iterations
        "gtol": 1e-4,  # converged: gradient ∞-norm in θ below gtol
        "patience": 3,
        "max_step": 1.0,  # largest |Δθ| of one step (θ = 0: start gains; Δθ = 1 ≈ ×2.5 on a gain at factor 10)
        "memory": 8,  # L-BFGS curvature pairs
        "lr": 0.03,  # Adam step in θ (method = 'adam')
        "clip": 1.0,  # global-norm clip of the θ-gradient (method = 'adam')
        "checkpoint_every": 1,  # iterations between checkpoints
        "bound_factor": 10.0,  # box [g0/f, g0·f] around the start gains, unless lo/hi are given
        "lo": {"m_bar": [], "zeta": [], "omega_n": []},  # explicit lower bounds (1 or n values)
        "hi": {"m_bar": [], "zeta": [], "omega_n": []},  # explicit upper bounds (1 or n values)
        "horizon": "full",  # 'full': the whole circle; 'windows': vmapped shorter windows
        "windows": 8,  # number of windows (horizon = 'windows')
        "window_s": 4.0,  # [s] length of each window
        "skip_s": 0.5,  # [s] start-up transient of a window left out of the loss
        "segment": 1000,  # control periods per checkpointed segment (0: no checkpointing)
        "mode": "rev",  # 'rev' (reverse mode) or 'fwd' (forward mode) gradient
        "weights": {  # tuning/losses.py:LossWeights
            "rms": [1.0, 1.0, 1.0],  # [1] on RMS error x, y, z [mm]
            "rot": 1.0,  # [mm/mrad] on the RMS tool-orientation error per axis [mrad]
            "smax": 0.1,  # [1] on the smooth max |e| per axis [mm]
            "temperature": 0.01,  # [mm] smooth-max temperature
            "sat": 100.0,  # [mm] on mean squared current excess over sat_frac·u_max
            "sat_frac": 0.8,  # [-]
            "chatter": 1.0,  # [mm/mA²] on mean squared current increment
            "diverged": 1000.0,  # [mm] penalty of a diverged rollout
        },
        "robust": {  # objective = 'robust' (tuning/robust.py:robust_objective)
            "plants": 8,  # training plants drawn from [montecarlo.params] (a fixed sample)
            "seed": 1,  # their PRNG seed (the held-out check below uses another)
            "risk": "entropic",  # 'entropic' (tau*log mean exp(loss/tau): a smooth soft max), 'mean', 'cvar' or 'max'
            "alpha": 0.25,  # cvar: mean of the worst alpha fraction
            "temperature": 1.0,  # [mm-equivalent] tau of the entropic risk
            "weight": 1.0,  # weight of the risk term
            "windows": 3,  # training windows of the circle per plant
            "window_s": 2.0,  # [s] each
            "margin_factor": 1.5,  # stated gain margin: the loop must stay stable with m_bar x this factor
            "rho_target": 1.0,  # spectral radius it must stay below there
            "margin_weight": 1e5,  # [loss per unit of spectral radius] above the target: close to a hard constraint
            "margin_width": 1e-5,  # softplus width of that hinge in spectral radius (inactive below target - ~5 widths)
            "margin_points": 64,  # operating points of the hinge along the task: the certificate's (hydrojax.stability.DEFAULT_POINTS), so the stated margin holds where it is reported
        },
        "heldout": {"plants": 32, "seed": 7},  # Monte Carlo check of start and tuned gains, whole task (0: none);
        # the 1024-plant study is hydrojax montecarlo --gains out/tune/gains.json
    },
    # Monte Carlo robustness study (tuning/montecarlo.py, experiments/montecarlo.py, MONTECARLO.md)
    "montecarlo": {
        "seed": 0,  # PRNG seed of the evaluation sample (plants and encoder noise)
        "n": 1024,  # plants
        "chunk": 128,  # plants per device per compiled call (throughput still rises past 100; PERF-NOTES)
        "horizon": 0.0,  # [s] simulated part of the circle; 0: the whole circle
        "dtype": "float64",  # or "float32"
        "encoder_noise": True,  # add each plant's encoder noise to the measured positions
        # PlantOptions flags the study switches on (over [plant]); the nominal plant has them off
        "plant": {"dead_zone": True, "hysteresis": True, "friction": True},
        # one entry per uncertain parameter, each replacing that entry of
        # tuning.montecarlo.DEFAULT_PARAMS; dist = "none" switches one off
        "params": {},
        # robust tuning against the distribution
        "robust": {
            "steps": 40,  # optimiser steps
            "batch": 8,  # sampled plants per step
            "risk": "mean",  # "mean" or "cvar" of tracking_loss over the batch
            "alpha": 0.25,  # CVaR: mean of the worst alpha fraction of the batch
            "resample": True,  # new plants each step (else one fixed batch)
            "seed": 1,  # PRNG seed of the training plants (distinct from the evaluation sample)
            "window": 1.0,  # [s] length of each training window of the circle
            "windows": 2,  # windows spread over the circle
            "lr": 0.05,  # Adam step on the unconstrained gain parameters
            "bound_factor": 10.0,  # gains kept in [g0 / f, g0 * f]
        },
    },
}


class ConfigError(UserError):
    """A config value that hydrojax will not run with; the message names the key (and the file or
    the command-line flag it came from)."""


def _check_numbers(key, value, default):
    """A list-typed key: one number or a list of numbers (a list of such lists where the default
    is one, e.g. task.plane), every one finite."""
    if key.endswith("task.segments"):  # a list of tables: checked by hydrojax.path (errors name the segment)
        if not isinstance(value, list) or not all(isinstance(x, dict) for x in value):
            raise ConfigError(f"{key}: expected a list of tables like {{line = [x, y, z], speed = v}}, got {value!r}")
        return
    nested = bool(default) and isinstance(default[0], list)
    items = value if isinstance(value, list) else [value]
    if nested and not isinstance(value, list):
        raise ConfigError(f"{key}: expected a list of lists of numbers, got {value!r}")
    for i, item in enumerate(items):
        if nested:
            if not isinstance(item, list):
                raise ConfigError(f"{key}[{i}]: expected a list of numbers, got {item!r}")
            _check_numbers(f"{key}[{i}]", item, [0.0])
            continue
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise ConfigError(f"{key}[{i}]: expected a number, got {type(item).__name__} ({item!r})")
        if not math.isfinite(item):
            raise ConfigError(f"{key}[{i}]: must be finite, got {item}")


def _check_type(key, value, default):
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, list):
        ok = isinstance(value, (list, int, float)) and not isinstance(value, bool)
    elif isinstance(default, dict):
        ok = isinstance(value, dict)
    else:  # pragma: no cover
        ok = True
    if not ok:
        raise ConfigError(f"{key}: expected {type(default).__name__}, got {type(value).__name__} ({value!r})")
    if isinstance(default, list):
        _check_numbers(key, value, default)
    if isinstance(value, float) and not np.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value}")


def merge(base: dict, user: dict, prefix: str = "", schema: dict | None = None) -> dict:
    """``user`` over ``base``, refusing keys the schema does not know (sections [tuning] and
    [montecarlo] are checked by their own modules against their own defaults)."""
    schema = base if schema is None else schema
    out = copy.deepcopy(base)
    for key, value in user.items():
        name = f"{prefix}{key}"
        if key not in schema:
            known = ", ".join(sorted(schema)) or "(none)"
            raise ConfigError(f"{name}: unknown key (known: {known})")
        default = schema[key]
        _check_type(name, value, default)
        if isinstance(default, dict) and default:
            out[key] = merge(out[key], value, f"{name}.", default)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load(path=None, overrides: dict | None = None, flags: dict | None = None) -> dict:
    """The merged config: defaults, then the TOML file at ``path`` (if any), then ``overrides``.

    flags: {dotted key: command-line flag} of the overrides that came from flags (e.g.
    ``{"montecarlo.n": "--n"}``): an error on such a key names the flag, ``--n (montecarlo.n): ...``;
    an error on another key names the file. Errors are ``ConfigError``."""
    cfg = copy.deepcopy(DEFAULTS)
    flags = {k: f for k, f in (flags or {}).items() if _has(overrides or {}, k)}
    try:
        if path is not None:
            path = Path(path)
            if path.is_dir():
                raise ConfigError(f"config file {path}: is a folder, expected a TOML file")
            if not path.is_file():
                raise ConfigError(f"config file not found: {path}")
            try:
                with open(path, "rb") as f:
                    user = tomllib.load(f)
            except tomllib.TOMLDecodeError as err:
                raise ConfigError(f"{path}: not valid TOML ({err})") from None
            except UnicodeDecodeError as err:
                raise ConfigError(f"{path}: not valid TOML (not UTF-8 text: {err.reason} at byte {err.start})") from None
            except OSError as err:
                raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from None
            try:
                cfg = merge(cfg, user)
            except ConfigError as err:
                raise ConfigError(f"{path}: {err}") from None
            tp = cfg["task"]["path"]
            if tp and not Path(tp).is_absolute():  # a tool path relative to the config file
                cfg["task"]["path"] = str((path.parent / tp).resolve())  # absolute: a shown config works anywhere
        if overrides:
            cfg = merge(cfg, overrides)
        _validate(cfg)
    except ConfigError as err:
        raise ConfigError(_attribute(str(err), flags, path)) from None
    return cfg


def _has(d: dict, dotted: str) -> bool:
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return False
        d = d[part]
    return True


def _attribute(msg: str, flags: dict, path) -> str:
    """Name the flag (or the file) a config error came from."""
    if path is not None and (msg.startswith(f"{path}:") or msg.startswith("config file")):
        return msg
    for key, flag in flags.items():
        if msg.startswith(f"{key}:") or msg.startswith(f"{key} ") or msg.startswith(f"{key}["):
            return f"{flag} ({key}){msg[len(key):]}"
    return f"{path}: {msg}" if path is not None else msg


def _validate(cfg):
    def positive(key, x):
        if not x > 0:
            raise ConfigError(f"{key}: must be > 0, got {x}")

    positive("controller.L", cfg["controller"]["L"])
    positive("task.radius", cfg["task"]["radius"])
    positive("task.speed", cfg["task"]["speed"])
    positive("task.revolutions", cfg["task"]["revolutions"])
    positive("plant.substeps", cfg["plant"]["substeps"])
    if cfg["task"]["ramp"] < 0:
        raise ConfigError(f"task.ramp: must be >= 0 s, got {cfg['task']['ramp']}")
    from hydrojax.urdf import check_payload_mass  # one check, one message, for the API and the config

    try:
        check_payload_mass(cfg["arm"]["payload"], "arm.payload")
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if cfg["plant"]["flow"] not in ("nonlinear", "linear"):
        raise ConfigError(f"plant.flow: must be 'nonlinear' or 'linear', got {cfg['plant']['flow']!r}")
    if cfg["plant"]["integrator"] not in ("semi_implicit_euler", "rk4"):
        raise ConfigError(f"plant.integrator: must be 'semi_implicit_euler' or 'rk4', got {cfg['plant']['integrator']!r}")
    from hydrojax.controllers import DEFAULT_ACCEL_FILTER_HZ, KINDS  # imported here: after the command set up JAX

    if cfg["controller"]["kind"] not in KINDS:
        raise ConfigError(f"controller.kind: must be one of {', '.join(KINDS)}, got {cfg['controller']['kind']!r}")
    f_c, nyquist = cfg["controller"]["accel_filter_hz"], 0.5 / cfg["controller"]["L"]
    if f_c < 0 or (cfg["controller"]["kind"] == "tdc_accel" and not (f_c or DEFAULT_ACCEL_FILTER_HZ) < nyquist):
        raise ConfigError(f"controller.accel_filter_hz: must be > 0 and below the Nyquist frequency 1/(2 L) = "
                          f"{nyquist:g} Hz (0: the built-in {DEFAULT_ACCEL_FILTER_HZ:g} Hz), got {f_c}")
    for key in ("m_bar", "zeta", "omega_n"):
        vals = np.atleast_1d(np.asarray(cfg["controller"][key], dtype=float))
        if vals.size and not (np.all(np.isfinite(vals)) and np.all(vals > 0)):
            raise ConfigError(f"controller.{key}: every value must be finite and > 0, got {cfg['controller'][key]}")
    _validate_montecarlo(cfg["montecarlo"])
    _validate_tuning(cfg["tuning"])
    t = cfg["task"]
    if t["path"] and t["segments"]:
        raise ConfigError("task.path and task.segments: give one of them, not both")
    if t["segments"] and len(t["start"]) != 3:
        raise ConfigError(f"task.start: expected the 3 coordinates [m] of the segments' first point, got {t['start']!r}")
    if t["start"] and not t["segments"]:
        raise ConfigError("task.start: only used with task.segments")
    c = cfg["task"]["centre"]
    if c != [] and (not isinstance(c, list) or len(c) != 3):
        raise ConfigError(f"task.centre: expected 3 numbers [m], got {c!r}")


def _validate_montecarlo(mc):
    def check(key, ok, what):
        if not ok:
            raise ConfigError(f"montecarlo.{key}: {what}")

    check("seed", mc["seed"] >= 0, f"must be >= 0, got {mc['seed']}")
    check("n", mc["n"] >= 1, f"must be >= 1 plant, got {mc['n']}")
    check("chunk", mc["chunk"] >= 1, f"must be >= 1 plant, got {mc['chunk']}")
    check("horizon", mc["horizon"] >= 0, f"must be >= 0 s (0: the whole circle), got {mc['horizon']}")
    check("dtype", mc["dtype"] in ("float64", "float32"), f"must be 'float64' or 'float32', got {mc['dtype']!r}")
    for flag, v in mc["plant"].items():
        check(f"plant.{flag}", isinstance(v, bool), f"expected true or false, got {v!r}")
    r = mc["robust"]
    check("robust.steps", r["steps"] >= 0, f"must be >= 0, got {r['steps']}")
    check("robust.batch", r["batch"] >= 1, f"must be >= 1 plant, got {r['batch']}")
    check("robust.risk", r["risk"] in ("mean", "cvar"), f"must be 'mean' or 'cvar', got {r['risk']!r}")
    check("robust.alpha", 0 < r["alpha"] <= 1, f"must be in (0, 1], got {r['alpha']}")
    check("robust.window", r["window"] > 0, f"must be > 0 s, got {r['window']}")
    check("robust.windows", r["windows"] >= 1, f"must be >= 1, got {r['windows']}")
    check("robust.lr", r["lr"] > 0, f"must be > 0, got {r['lr']}")
    check("robust.bound_factor", r["bound_factor"] > 1, f"must be > 1, got {r['bound_factor']}")
    from tuning.montecarlo import parse_spec  # the distributions' own checks (ValueError naming the key)

    try:
        parse_spec(mc["params"])
    except ValueError as err:
        raise ConfigError(str(err)) from None


def _validate_tuning(t):
    def positive(key, x):
        if not x > 0:
            raise ConfigError(f"tuning.{key}: must be > 0, got {x}")

    def choice(key, x, options):
        if x not in options:
            raise ConfigError(f"tuning.{key}: must be one of {', '.join(map(repr, options))}, got {x!r}")

    if t["iterations"] < 0:
        raise ConfigError(f"tuning.iterations: must be >= 0, got {t['iterations']}")
    for key in ("lr", "clip", "patience", "checkpoint_every", "windows", "window_s", "max_step", "memory"):
        positive(key, t[key])
    for key in ("ftol", "gtol", "skip_s", "segment"):
        if t[key] < 0:
            raise ConfigError(f"tuning.{key}: must be >= 0, got {t[key]}")
    if not t["skip_s"] < t["window_s"]:
        raise ConfigError(f"tuning.skip_s: must be < tuning.window_s ({t['window_s']} s), got {t['skip_s']}")
    if not t["bound_factor"] > 1:
        raise ConfigError(f"tuning.bound_factor: must be > 1, got {t['bound_factor']}")
    choice("horizon", t["horizon"], ("full", "windows"))
    choice("mode", t["mode"], ("rev", "fwd"))
    choice("method", t["method"], ("lbfgs", "adam"))
    choice("objective", t["objective"], ("robust", "nominal"))
    r = t["robust"]
    choice("robust.risk", r["risk"], ("entropic", "mean", "cvar", "max"))
    for key in ("plants", "windows", "window_s", "margin_factor", "rho_target", "margin_points", "temperature",
                "margin_width"):
        if not r[key] > 0:
            raise ConfigError(f"tuning.robust.{key}: must be > 0, got {r[key]}")
    for key in ("weight", "margin_weight", "seed"):
        if r[key] < 0:
            raise ConfigError(f"tuning.robust.{key}: must be >= 0, got {r[key]}")
    if not 0 < r["alpha"] <= 1:
        raise ConfigError(f"tuning.robust.alpha: must be in (0, 1], got {r['alpha']}")
    if r["margin_points"] < 2:
        raise ConfigError(f"tuning.robust.margin_points: must be >= 2, got {r['margin_points']}")
    h = t["heldout"]
    if h["plants"] < 0 or h["seed"] < 0:
        raise ConfigError(f"tuning.heldout: plants and seed must be >= 0, got {h}")
    for side in ("lo", "hi"):
        for key, v in t[side].items():
            vals = np.atleast_1d(np.asarray(v, dtype=float))
            if vals.size and not (np.all(np.isfinite(vals)) and np.all(vals > 0)):
                bad = [j + 1 for j in np.flatnonzero(~(np.isfinite(vals) & (vals > 0)))]
                raise ConfigError(f"tuning.{side}.{key}: bounds must be finite and > 0, got {v} (joints {bad})")
    for key in ("m_bar", "zeta", "omega_n"):
        lo = np.atleast_1d(np.asarray(t["lo"][key], dtype=float))
        hi = np.atleast_1d(np.asarray(t["hi"][key], dtype=float))
        if lo.size and hi.size:
            try:
                lo_b, hi_b = np.broadcast_arrays(lo, hi)
            except ValueError:
                raise ConfigError(f"tuning.lo.{key} and tuning.hi.{key}: {lo.size} and {hi.size} values do not match") from None
            bad = np.flatnonzero(~(lo_b < hi_b))
            if bad.size:
                j = bad[0]
                raise ConfigError(f"tuning.lo.{key} > tuning.hi.{key} for joint {j + 1}: {lo_b[j]} >= {hi_b[j]} (lower must be < upper)")
    w = t["weights"]
    rms = np.atleast_1d(np.asarray(w["rms"], dtype=float))
    if rms.size not in (1, 3) or np.any(rms < 0):
        raise ConfigError(f"tuning.weights.rms: expected 1 or 3 values >= 0 (x, y, z), got {w['rms']}")
    for key in ("smax", "sat", "chatter", "diverged", "rot"):
        if w[key] < 0:
            raise ConfigError(f"tuning.weights.{key}: must be >= 0, got {w[key]}")
    positive("weights.temperature", w["temperature"])
    if not 0 < w["sat_frac"] <= 1:
        raise ConfigError(f"tuning.weights.sat_frac: must be in (0, 1], got {w['sat_frac']}")


# --- the effective config as TOML (``hydrojax config show``) --------------------------------------

def _toml_value(v) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML form for {type(v).__name__} {v!r}")


def _toml_key(k: str) -> str:
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def to_toml(cfg: dict, prefix: str = "") -> str:
    """A config dict as TOML text that ``load`` reads back to the same dict: the keys of a table
    first, then its non-empty sub-tables as [section.sub] headers."""
    lines = []
    tables = {k: v for k, v in cfg.items() if isinstance(v, dict) and v}
    for k, v in cfg.items():
        if k not in tables:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in tables.items():
        name = f"{prefix}{_toml_key(k)}"
        body = to_toml(v, f"{name}.")
        lines += ["", f"[{name}]", body] if body else ["", f"[{name}]"]
    return "\n".join(lines).strip("\n")


def main(argv=None) -> int:
    """``hydrojax config show [--config F]``: the effective config (built-in defaults merged with
    the file, checked as every command checks it) printed as TOML, a file to start from."""
    import argparse

    ap = argparse.ArgumentParser(prog="hydrojax config", description="the effective config (defaults merged "
                                 "with a file) as TOML; exit 2 on a config error")
    sub = ap.add_subparsers(dest="action", required=True)
    show = sub.add_parser("show", help="print the effective config as TOML (redirect it to a file to start one)")
    show.add_argument("--config", help="TOML config to merge over the defaults (default: none)")
    args = ap.parse_args(argv)
    print(to_toml(load(args.config)))
    return 0
