"""TOML configs: the built-in defaults, merging a user file over them, and building the objects.

A config error (unknown key, wrong type, non-physical value) is a ``ConfigError`` that names the
key and the reason. Sections: [arm], [plant], [controller], [task], [tuning], [montecarlo].
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np

# Defaults. A value's type is the type the key accepts; a list means "one number or one per joint".
DEFAULTS = {
    "arm": {
        "urdf": "",  # empty: the built-in arm
        "params": "",  # empty: the built-in actuator table
        "payload": 250.0,  # [kg]
    },
    "plant": {
        "flow": "nonlinear",
        "spool_lag": False,
        "dead_zone": False,
        "hysteresis": False,
        "friction": False,
        "integrator": "semi_implicit_euler",
        "substeps": 1,
    },
    "controller": {
        "kind": "tdc",
        "L": 1e-3,  # [s]
        "m_bar": [],  # empty: the built-in defaults (experiments/defaults.py)
        "zeta": [],
        "omega_n": [],
    },
    "task": {
        "centre": [],  # empty: the arm's [task] table
        "radius": 0.3,
        "speed": 5.0,  # [deg/s]
        "revolutions": 1.0,
        "ramp": 2.0,  # [s]
        "plane": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        "q_nominal": [],
    },
    "tuning": {},
    "montecarlo": {},
}


class ConfigError(ValueError):
    """A config value that hydrojax will not run with; the message names the key."""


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


def load(path=None, overrides: dict | None = None) -> dict:
    """The merged config: defaults, then the TOML file at ``path`` (if any), then ``overrides``."""
    cfg = copy.deepcopy(DEFAULTS)
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            with open(path, "rb") as f:
                user = tomllib.load(f)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{path}: not valid TOML ({err})") from None
        cfg = merge(cfg, user)
    if overrides:
        cfg = merge(cfg, overrides)
    _validate(cfg)
    return cfg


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
    if cfg["arm"]["payload"] < 0:
        raise ConfigError(f"arm.payload: must be >= 0 kg, got {cfg['arm']['payload']}")
    if cfg["plant"]["flow"] not in ("nonlinear", "linear"):
        raise ConfigError(f"plant.flow: must be 'nonlinear' or 'linear', got {cfg['plant']['flow']!r}")
    if cfg["plant"]["integrator"] not in ("semi_implicit_euler", "rk4"):
        raise ConfigError(f"plant.integrator: must be 'semi_implicit_euler' or 'rk4', got {cfg['plant']['integrator']!r}")
    if cfg["controller"]["kind"] not in ("tdc", "pid", "pid_position"):
        raise ConfigError(f"controller.kind: must be 'tdc', 'pid' or 'pid_position', got {cfg['controller']['kind']!r}")
    for key in ("m_bar", "zeta", "omega_n"):
        vals = np.atleast_1d(np.asarray(cfg["controller"][key], dtype=float))
        if vals.size and not (np.all(np.isfinite(vals)) and np.all(vals > 0)):
            raise ConfigError(f"controller.{key}: every value must be finite and > 0, got {cfg['controller'][key]}")
    c = cfg["task"]["centre"]
    if c != [] and (not isinstance(c, list) or len(c) != 3):
        raise ConfigError(f"task.centre: expected 3 numbers [m], got {c!r}")
