"""Gains on disk: ``gains.json`` with m̄, ζ, ω_n and the equivalent PID gains at L (eq. 9), and
the feed-forward (its kind and per-joint coefficients ``ff``, ``hydrojax.controllers.feedforward``),
ready for a real controller; and reading it back with validation."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hydrojax.controllers import FEEDBACK, Gains, check_gains, tdc_to_pid, with_ff
from hydrojax.controllers import feedforward as ff_

UNITS = {
    "m_bar": "mA/(rad/s^2) (prismatic joint: mA/(m/s^2))",
    "zeta": "-",
    "omega_n": "rad/s",
    "Kp": "mA/rad (mA/m)",
    "Ki": "mA/(rad s) (mA/(m s))",
    "Kd": "mA/(rad/s) (mA/(m/s))",
    "L": "s",
}


FF_LAWS = {
    "velocity": "u_ff(k) = ff * (q_d(k+1) - q_d(k)) / L, added to u(k) (the feedback memory keeps u(k) - u_ff(k))",
    "model": "u_ff(k) = ff * (valve current of the nominal model's inversion at q_d(k)), added to u(k)",
}


def gains_to_json(gains: Gains, L: float, joint_names=None, *, feedforward: str = "none", **extra) -> dict:
    """The JSON object of a gain set: m̄, ζ, ω_n, their PID form at L, L, the joints, the units and
    the law; with a feed-forward ('velocity' or 'model') its kind, coefficients ``ff`` and law."""
    pid = tdc_to_pid(gains, L)
    out = {k: np.asarray(getattr(gains, k), dtype=float).tolist() for k in FEEDBACK}
    out.update({k: np.asarray(v, dtype=float).tolist() for k, v in pid._asdict().items()})
    out["L"] = float(L)
    if joint_names is not None:
        out["joints"] = list(joint_names)
    out["units"] = dict(UNITS)
    out["law"] = "u(k) = u(k-1) + L*Kd*[(e1-2e2+e3)/L^2 + (Kp/Kd)(e1-e2)/L + (Ki/Kd) e1], e = q_d - q (paper eq. 8, 9)"
    out["feedforward"] = feedforward
    if feedforward != "none":
        out["ff"] = np.asarray(gains.ff, dtype=float).tolist()
        out["units"]["ff"] = ff_.UNITS[feedforward]
        out["ff_law"] = FF_LAWS[feedforward]
    out.update(extra)
    return out


def save_gains(path, gains: Gains, L: float, *, joint_names=None, feedforward: str = "none", **extra) -> str:
    """Atomic strict-JSON write of ``gains_to_json`` to ``path``."""
    from experiments.runtime import files

    files.write_json(path, gains_to_json(gains, L, joint_names, feedforward=feedforward, **extra))
    return str(path)


def gains_for(run, path) -> Gains:
    """The gains of a command's ``--gains`` file, checked against the run's arm (n joints, their
    names), sampling time and feed-forward, or the run's own (config or default) gains without one."""
    if not path:
        return run.gains
    return load_gains(path, run.model.n, run.rcfg.L, feedforward=run.rcfg.feedforward, joint_names=run.model.body.joint_names)


def load_gains(path, n: int, L: float | None = None, *, feedforward: str | None = None, joint_names=None) -> Gains:
    """Read m̄, ζ, ω_n (n,) (and ``ff`` with a feed-forward) from a gains.json; ValueError naming
    the file and key on bad content, and when the file's feed-forward ('none' when it names
    none) is not the run's ``feedforward`` (None: take the file's) (FileNotFoundError when it is
    missing). The file's control period ``L`` and joint names ``joints`` (``gains_to_json``
    writes both; a file without them is taken as made for this run) must be the run's ``L`` and
    ``joint_names`` when those are given."""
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
    vals = {key: _numbers(path, data, key, n, required=True) for key in FEEDBACK}
    kind = data.get("feedforward", "none")
    if kind not in ff_.FEEDFORWARDS:
        raise ValueError(f"{path}: feedforward must be one of {', '.join(map(repr, ff_.FEEDFORWARDS))}, got {kind!r}")
    if feedforward is not None and kind != feedforward:
        raise ValueError(f"{path}: made for feed-forward {kind!r}, but the config's controller.feedforward is "
                         f"{feedforward!r}: set controller.feedforward = {kind!r}, or use gains made for {feedforward!r}")
    ff = _numbers(path, data, "ff", n, required=kind != "none") if kind != "none" else None
    gains = with_ff(Gains(**{k: jnp.asarray(v) for k, v in vals.items()}), None if ff is None else jnp.asarray(ff))
    file_L = data.get("L", 1e-3 if L is None else L)
    if isinstance(file_L, bool) or not isinstance(file_L, (int, float)) or not (0 < file_L < 1e3):
        raise ValueError(f"{path}: L must be a number of seconds > 0, got {file_L!r}")
    _check_made_for(path, data, float(file_L), L, joint_names)
    try:
        check_gains(gains, L if L is not None else file_L)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    _check_pid(path, data, vals, float(file_L), n)
    return gains


PID_RTOL = 1e-6  # relative disagreement of a file's Kp, Ki, Kd with its m_bar, zeta, omega_n that is refused


def _numbers(path, data: dict, key: str, n: int, required: bool):
    """(n,) float array of ``data[key]``; ValueError naming the file and key when it is missing,
    not a list of n numbers, or holds a number too large for a float."""
    if key not in data:
        if required:
            raise ValueError(f"{path}: missing key {key!r}")
        return None
    raw = data[key]
    if not isinstance(raw, list) or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in raw):
        raise ValueError(f"{path}: {key} must be a list of {n} numbers (one per joint), got {raw!r}")
    for j, x in enumerate(raw):
        if isinstance(x, int) and abs(x) > 1e300:  # a float64 would overflow (or lose it silently)
            raise ValueError(f"{path}: {key}[{j}]: a {len(str(abs(x)))}-digit integer is too large for a gain")
    v = np.asarray(raw, dtype=float)
    if v.shape != (n,):
        raise ValueError(f"{path}: {key} must have {n} values (one per joint), got {v.size}")
    return v


def _check_pid(path, data: dict, vals: dict, L: float, n: int) -> None:
    """A file that also gives Kp, Ki, Kd (``gains_to_json`` writes them, for a real controller):
    they must be the PID form (eq. 9) of its m_bar, zeta, omega_n at its L, since hydrojax uses
    m_bar, zeta, omega_n and would silently ignore an edited Kp. ValueError naming the first
    disagreement."""
    pid = tdc_to_pid(Gains(**{k: np.asarray(v) for k, v in vals.items()}), L)
    for key in ("Kp", "Ki", "Kd"):
        given = _numbers(path, data, key, n, required=False)
        if given is None:
            continue
        want = np.asarray(getattr(pid, key), dtype=float)
        bad = np.flatnonzero(~(np.abs(given - want) <= PID_RTOL * np.abs(want)))
        if bad.size:
            j = int(bad[0])
            raise ValueError(f"{path}: {key}[{j}] = {given[j]:.6g} disagrees with m_bar, zeta, omega_n "
                             f"({want[j]:.6g} at L = {L:g} s, eq. 9); hydrojax uses m_bar, zeta, omega_n: "
                             f"correct them (or delete Kp, Ki, Kd, which are written for a real controller only)")


def _check_made_for(path, data: dict, file_L: float, L: float | None, joint_names) -> None:
    """ValueError when the file was made for another control period or another joint order than
    the run's (the gains are per joint, and tuned at their L)."""
    if L is not None and abs(file_L - L) > 1e-9 * L:
        raise ValueError(f"{path}: L = {file_L:g} s, but the config's controller.L is {L:g} s: these gains were made "
                         f"for another control period; retune at {L:g} s, or set controller.L = {file_L:g}")
    if "joints" not in data or joint_names is None:
        return
    names, want = data["joints"], [str(x) for x in joint_names]
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
        raise ValueError(f"{path}: joints must be a list of joint names, got {names!r}")
    if names != want:
        j = next((i for i, (a, b) in enumerate(zip(names, want)) if a != b), min(len(names), len(want)))
        got = names[j] if j < len(names) else "(none)"
        raise ValueError(f"{path}: joints[{j}] is {got!r}, the arm's joint {j + 1} is "
                         f"{want[j] if j < len(want) else '(none)'!r}: these gains were made for another arm or joint "
                         f"order (the arm's joints: {', '.join(want)})")
