"""Tracking metrics in the paper's Table-1 form: end-effector error per axis, RMS and max, in mm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.dynamics import tool_position
from hydrojax.rollout import Trajectory
from hydrojax.task import Reference


def tool_errors(model, traj: Trajectory, ref: Reference):
    """(K, 3) [m] tool position error p(q(t_{k+1})) − p_d(t_{k+1}) per period (world X, Y, Z).

    The forward kinematics runs in checkpointed batches of 1024 periods: a reverse-mode gradient
    recomputes each batch from q instead of keeping the intermediates of all K periods (278 MB
    of XLA temporaries on the full circle otherwise); the values are the same."""
    fk = jax.checkpoint(lambda q: tool_position(model, q))
    p = jax.lax.map(fk, traj.q, batch_size=1024)
    return p - ref.p_d[1:]


def table1(model, traj: Trajectory, ref: Reference) -> dict:
    """Host-side summary: ``{"errors_mm": {"rms": {x,y,z}, "max": {x,y,z}}, "joint_errors": ...}``.

    Max is of |error|. Joint errors in rad (m for prismatic) per joint. Also the saturation
    count and the divergence flag; a diverged run reports errors as NaN (not as numbers).
    """
    e = np.asarray(tool_errors(model, traj, ref)) * 1e3
    ej = np.asarray(traj.q - ref.q_d[1:])
    diverged = bool(traj.diverged)
    if diverged:
        e = np.full_like(e, np.nan)
    rms = np.sqrt(np.mean(e**2, axis=0))
    mx = np.max(np.abs(e), axis=0)
    axes = ("x", "y", "z")
    return {
        "errors_mm": {
            "rms": {a: float(r) for a, r in zip(axes, rms)},
            "max": {a: float(m) for a, m in zip(axes, mx)},
            "rms_3d": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
        },
        "joint_errors": {
            "rms": [float(x) for x in np.sqrt(np.mean(ej**2, axis=0))],
            "max": [float(x) for x in np.max(np.abs(ej), axis=0)],
        },
        "saturated_periods": int(np.asarray(traj.saturated).any(axis=1).sum()),
        "periods": int(ej.shape[0]),
        "diverged": diverged,
        "diverged_at_s": None if not diverged else float(traj.diverged_at) * float(ref.t[1] - ref.t[0]),
    }
