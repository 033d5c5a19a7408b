"""Gains on disk: ``gains.json`` with m̄, ζ, ω_n and the equivalent PID gains at L (eq. 9),
ready for a real controller; and reading it back with validation."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hydrojax.controllers import Gains, check_gains, tdc_to_pid

UNITS = {
    "m_bar": "mA/(rad/s^2) (prismatic joint: mA/(m/s^2))",
    "zeta": "-",
    "omega_n": "rad/s",
    "Kp": "mA/rad (mA/m)",
    "Ki": "mA/(rad s) (mA/(m s))",
    "Kd": "mA/(rad/s) (mA/(m/s))",
    "L": "s",
}


def gains_to_json(gains: Gains, L: float, joint_names=None, **extra) -> dict:
    pid = tdc_to_pid(gains, L)
    out = {k: np.asarray(v, dtype=float).tolist() for k, v in gains._asdict().items()}
    out.update({k: np.asarray(v, dtype=float).tolist() for k, v in pid._asdict().items()})
    out["L"] = float(L)
    if joint_names is not None:
        out["joints"] = list(joint_names)
    out["units"] = UNITS
    out["law"] = "u(k) = u(k-1) + L*Kd*[(e1-2e2+e3)/L^2 + (Kp/Kd)(e1-e2)/L + (Ki/Kd) e1], e = q_d - q (paper eq. 8, 9)"
    out.update(extra)
    return out


def save_gains(path, gains: Gains, L: float, joint_names=None, **extra) -> str:
    """Atomic strict-JSON write of ``gains_to_json`` to ``path``."""
    from experiments import safety

    safety.write_json(path, gains_to_json(gains, L, joint_names, **extra))
    return str(path)


def gains_for(run, path) -> Gains:
    """The gains of a command's ``--gains`` file, checked against the run's arm (n joints) and
    sampling time, or the run's own (config or default) gains without one."""
    return load_gains(path, run.model.n, run.rcfg.L) if path else run.gains


def load_gains(path, n: int, L: float | None = None) -> Gains:
    """Read m̄, ζ, ω_n (n,) from a gains.json; ValueError naming the file and key on bad content
    (FileNotFoundError when it is missing)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"gains file not found: {path}" + (" (a folder)" if path.is_dir() else ""))
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not valid JSON (not UTF-8 text: {err.reason} at byte {err.start})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object with m_bar, zeta, omega_n, got {type(data).__name__}")
    vals = {}
    for key in Gains._fields:
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r}")
        raw = data[key]
        if not isinstance(raw, list) or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in raw):
            raise ValueError(f"{path}: {key} must be a list of {n} numbers (one per joint), got {raw!r}")
        v = np.asarray(raw, dtype=float)
        if v.shape != (n,):
            raise ValueError(f"{path}: {key} must have {n} values (one per joint), got {v.size}")
        vals[key] = jnp.asarray(v)
    gains = Gains(**vals)
    file_L = data.get("L", 1e-3)
    if L is None and (isinstance(file_L, bool) or not isinstance(file_L, (int, float))):
        raise ValueError(f"{path}: L must be a number [s], got {file_L!r}")
    try:
        check_gains(gains, L if L is not None else file_L)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return gains
