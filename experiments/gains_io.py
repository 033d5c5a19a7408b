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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(gains_to_json(gains, L, joint_names, **extra), indent=2))
    tmp.replace(path)
    return str(path)


def load_gains(path, n: int, L: float | None = None) -> Gains:
    """Read m̄, ζ, ω_n (n,) from a gains.json; ValueError naming the file and key on bad content."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"gains file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    vals = {}
    for key in ("m_bar", "zeta", "omega_n"):
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r}")
        v = np.asarray(data[key], dtype=float)
        if v.shape != (n,):
            raise ValueError(f"{path}: {key} must have {n} values, got shape {v.shape}")
        vals[key] = jnp.asarray(v)
    gains = Gains(**vals)
    check_gains(gains, L if L is not None else data.get("L", 1e-3))
    return gains
