"""Tracking losses of the closed loop, differentiable with respect to the gains.

The task-space error of period k is e_k = p(q(t_{k+1})) − p_d(t_{k+1}) (forward kinematics of the
simulated joints against the target path, ``ref.p_d[1:]``), in mm. The loss, in mm-equivalents:

    loss = Σ_a w_rms[a] · RMS_a(e)                          RMS error per axis a ∈ {x, y, z}  [mm]
         + w_rot · Σ_a RMS_a(r)                              RMS tool-orientation error r      [mrad]
         + w_max · Σ_a τ · log Σ_k exp(|e_{k,a}| / τ)        smooth max of |e| per axis      [mm]
         + w_sat · mean_{k,j} max(0, |u_kj|/u_max,j − f)²     current-saturation penalty      [-]
         + w_chatter · mean_{k,j} (u_kj − u_{k−1,j})²         chatter: current increments     [mA²]
         + diverged · (1 + (K − k_div)/K)                     only when the rollout diverged

The log-sum-exp is an upper bound of the max, by at most τ·log K. ``|e|`` is the smooth
sqrt(e² + ε²). A diverged rollout (``Trajectory.diverged``) gets a large finite loss that is
larger the earlier it diverged, plus the error terms over the periods *before* divergence (the
rollout freezes the state from there on, so every value stays finite); the gradient is then the
gradient of that prefix error (it points toward a slower-growing instability), never NaN: every
square root, division and max sees safe values through the double-``where`` trick, and any
non-finite gradient entry left from inside the plant is zeroed at the end (``value_and_grad``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.analysis.metrics import pose_errors, tool_errors
from hydrojax.rollout import RolloutConfig, rollout
from hydrojax.task import Reference


class LossWeights(NamedTuple):
    """Weights of ``tracking_loss`` (loss in mm-equivalents); each a float or array."""

    rms: tuple = (1.0, 1.0, 1.0)  # (3,) [1] on the RMS error per axis x, y, z [mm]
    smax: float = 0.1  # [1] on the smooth max of |e| per axis (summed over x, y, z) [mm]
    temperature: float = 0.01  # [mm] log-sum-exp temperature τ of the smooth max
    sat: float = 100.0  # [mm] on the mean squared current excess over sat_frac·u_max [-]
    sat_frac: float = 0.8  # [-] fraction of u_max where the saturation penalty starts
    chatter: float = 1.0  # [mm/mA²] on the mean squared current increment [mA²]
    rot: float = 1.0  # [mm/mrad] on the RMS tool-orientation error per axis (summed over rx, ry, rz) [mrad]
    diverged: float = 1e3  # [mm] penalty of a diverged rollout (×(1 + fraction of horizon lost))

    def checked(self) -> "LossWeights":
        """These weights with rms as a (3,) array (one number: the same on x, y, z) and the others
        as floats; ValueError naming the weight when one is negative (temperature: not > 0;
        sat_frac: outside (0, 1]) or not finite."""
        rms = np.atleast_1d(np.asarray(self.rms, dtype=float))
        if rms.size not in (1, 3) or not np.all(np.isfinite(rms) & (rms >= 0)):
            raise ValueError(f"rms: expected 1 or 3 values >= 0 (x, y, z), got {np.asarray(self.rms).tolist()}")
        out = {k: float(v) for k, v in self._asdict().items() if k != "rms"}
        for k, v in out.items():
            if not np.isfinite(v):
                raise ValueError(f"{k}: must be finite, got {v}")
        for k in ("smax", "sat", "chatter", "diverged", "rot"):
            if out[k] < 0:
                raise ValueError(f"{k}: must be >= 0, got {out[k]}")
        if not out["temperature"] > 0:
            raise ValueError(f"temperature: must be > 0, got {out['temperature']}")
        if not 0 < out["sat_frac"] <= 1:
            raise ValueError(f"sat_frac: must be in (0, 1], got {out['sat_frac']}")
        return LossWeights(rms=jnp.broadcast_to(jnp.asarray(rms), (3,)), **out)


def training_plant(opts):
    """The plant options a training loss sees: ``opts`` with the exact encoder instead of the
    quantised one. Through the quantiser the loss is a staircase at the scale of one encoder
    count (its gradient is the straight-through one), and a line search stalls on its steps ('no
    descent' after a few iterations); the noise stays. Evaluate tuned gains on ``opts`` itself."""
    import dataclasses

    return dataclasses.replace(opts, quantise=False)


def _safe_sqrt(x):
    """sqrt with a finite gradient at 0 (double where)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _smooth_abs(x, eps=1e-6):
    return jnp.sqrt(x * x + eps * eps)


def errors_mm(model, traj, ref: Reference):
    """(K, 3) [mm] tool position error per period, world X, Y, Z."""
    return tool_errors(model, traj, ref) * 1e3


def loss_from_trajectory(model, traj, ref: Reference, *, weights: LossWeights, skip: int = 0):
    """The loss of an already simulated trajectory; see ``tracking_loss``. ``skip``: periods at
    the start left out of the error terms (start-up transient of a window)."""
    w = LossWeights(*(jnp.asarray(x) for x in weights))
    e, r = pose_errors(model, traj, ref)
    e, r = e * 1e3, r * 1e3  # [mm], [mrad]
    K = e.shape[0]
    k = jnp.arange(K)
    valid = (k < traj.diverged_at) & (k >= skip)  # periods before divergence (state frozen after)
    nv = jnp.maximum(jnp.sum(valid), 1)
    e = jnp.where(valid[:, None], e, 0.0)
    r = jnp.where(valid[:, None], r, 0.0)
    ms = jnp.sum(e * e, axis=0) / nv  # (3,) [mm²]
    rms = _safe_sqrt(ms)
    rms_rot = _safe_sqrt(jnp.sum(r * r, axis=0) / nv)  # (3,) [mrad]
    a = jnp.where(valid[:, None], _smooth_abs(e), -1e6)  # finite stand-in for −inf: exp(−1e6/τ) = 0
    tau = w.temperature
    smax = tau * jax.nn.logsumexp(a / tau, axis=0)  # (3,) [mm] ≥ max |e|
    smax = jnp.where(jnp.sum(valid) > 0, smax, 0.0)
    u = traj.u
    u_max = jnp.broadcast_to(model.hyd.u_max, u.shape[1:])
    excess = jnp.maximum(jnp.abs(u) / u_max - w.sat_frac, 0.0)
    vk = valid[:, None]
    sat = jnp.sum(jnp.where(vk, excess**2, 0.0)) / (nv * u.shape[1])
    du = jnp.diff(u, axis=0)
    vd = valid[1:, None] & valid[:-1, None]
    chatter = jnp.sum(jnp.where(vd, du * du, 0.0)) / (jnp.maximum(jnp.sum(vd[:, 0]), 1) * u.shape[1])
    lost = (K - traj.diverged_at) / K
    pen = jnp.where(traj.diverged, w.diverged * (1.0 + lost), 0.0)
    terms = {
        "rms": jnp.sum(w.rms * rms),
        "rot": w.rot * jnp.sum(rms_rot),
        "smax": w.smax * jnp.sum(smax),
        "sat": w.sat * sat,
        "chatter": w.chatter * chatter,
        "diverged": pen,
    }
    loss = sum(terms.values())
    emax = jnp.max(jnp.abs(e), axis=0)
    aux = {
        "rms_mm": rms,  # (3,) [mm] over the valid periods
        "rms_mrad": rms_rot,  # (3,) [mrad] tool orientation, over the valid periods
        "max_mm": emax,  # (3,) [mm]
        "diverged": traj.diverged,
        "diverged_at": traj.diverged_at,
        "saturated": jnp.sum(jnp.any(traj.saturated, axis=1)),
        "chatter_mA2": chatter,
        "terms": terms,
    }
    return loss, aux


def tracking_loss(model, gains, ref: Reference, *, cfg: RolloutConfig, weights: LossWeights = LossWeights(), skip: int = 0,
                  start=None):
    """Closed-loop loss of gains along a reference. Pure JAX (jit/grad/vmap over any argument but
    ``cfg`` and ``skip``, which are static).

    model: the plant; gains: ``Gains`` of (n,); ref: ``Reference`` with K+1 samples (its ``ff``,
    the feed-forward basis, passed on); cfg: loop choices (``cfg.segment`` > 0 checkpoints the
    rollout for long horizons); weights: see ``LossWeights``; skip: periods excluded from the
    error terms at the start; start: the closed-loop ``Carry`` the run starts from
    (``hydrojax.rollout.carries_at``; None: at rest at ref.q_d[0]), with the encoder noise of the
    task's periods from ref.t[0]/L on (``hydrojax.rollout.rollout``'s ``first``).
    Returns (loss: () [mm-equivalent], aux: dict with rms_mm (3,), max_mm (3,) [mm], diverged (),
    diverged_at (), saturated () periods, chatter_mA2 (), terms (dict of the loss terms)).
    """
    # a window started on the moving arm sees the encoder noise of its periods of the task
    first = 0 if start is None else jnp.round(ref.t[0] / cfg.L).astype(jnp.int32)
    traj = rollout(model, gains, ref.q_d, cfg, ff=ref.ff, start=start, first=first)
    return loss_from_trajectory(model, traj, ref, weights=weights, skip=skip)


def window_starts(K: int, n_windows: int, length: int, *, first: int = 0) -> np.ndarray:
    """(n_windows,) int: the first periods of ``windows``' windows, evenly spread over [first, K − length]."""
    if not 0 < length <= K - first:
        raise ValueError(f"window length must be in 1..{K - first} periods, got {length}")
    if n_windows < 1:
        raise ValueError(f"n_windows must be >= 1, got {n_windows}")
    return np.linspace(first, K - length, n_windows).round().astype(int)


def windows(ref: Reference, n_windows: int, length: int, first: int = 0) -> Reference:
    """A batch of ``n_windows`` sub-references of ``length`` periods (length+1 samples) starting at
    ``window_starts``; a leading batch axis on every field, R_d included when the path gives one
    orientation per sample ((K+1, 3, 3) → (B, length+1, 3, 3)), a constant (3, 3) R_d shared, the
    feed-forward basis ff (K, n) → (B, length, n). Host-side (numpy slicing). A window's rollout
    starts at rest at its first sample unless given the task's closed-loop state there
    (``start_states``; ``windowed_loss``'s ``starts``)."""
    K = ref.q_d.shape[0] - 1
    starts = window_starts(K, n_windows, length, first=first)
    idx = starts[:, None] + np.arange(length + 1)[None, :]
    return Reference(
        t=jnp.asarray(np.asarray(ref.t)[idx]),
        p_d=jnp.asarray(np.asarray(ref.p_d)[idx]),
        R_d=ref.R_d if ref.R_d.ndim == 2 else jnp.asarray(np.asarray(ref.R_d)[idx]),
        q_d=jnp.asarray(np.asarray(ref.q_d)[idx]),
        ff=None if ref.ff is None else jnp.asarray(np.asarray(ref.ff)[idx[:, :-1]]),
    )


def start_states(model, gains, ref: Reference, cfg: RolloutConfig, n_windows: int, length: int, first: int = 0):
    """The closed-loop state of the task at the start of each of ``windows``' windows: a ``Carry``
    with a leading (n_windows,) axis (``hydrojax.rollout.carries_at``), of a run of ``gains`` (the
    start gains) along the whole ``ref`` from rest on ``model`` with the loop choices ``cfg``, so
    a window starts on the moving arm (joint states, pressures, spool, valve memory, the
    controller's memory) instead of at rest while the reference is already moving. A window at
    the task's start starts at rest, as the task does. Jit-able over model and gains."""
    from hydrojax.rollout import carries_at

    K = ref.q_d.shape[0] - 1
    return carries_at(model, gains, ref.q_d, cfg, window_starts(K, n_windows, length, first=first), ff=ref.ff)


def windowed_loss(model, gains, wref: Reference, *, cfg: RolloutConfig, weights: LossWeights = LossWeights(), skip: int = 0,
                  starts=None):
    """Mean of ``tracking_loss`` over a batch of windows (``windows``), the rollouts vmapped, each
    from its closed-loop state ``starts`` (a ``Carry`` with a leading window axis, ``start_states``;
    None: each window at rest). Cheaper than the full circle; the tuned gains are to be evaluated
    on the full circle. aux: rms_mm (3,) = sqrt(mean over windows of RMS²), max_mm (3,) = max over
    windows, diverged = any window diverged."""
    f = lambda w, s: tracking_loss(model, gains, w, cfg=cfg, weights=weights, skip=skip, start=s)  # noqa: E731
    axes = Reference(0, 0, 0 if wref.R_d.ndim == 4 else None, 0, None if wref.ff is None else 0)
    loss, aux = jax.vmap(f, in_axes=(axes, None if starts is None else 0))(wref, starts)
    out = {
        "rms_mm": jnp.sqrt(jnp.mean(aux["rms_mm"] ** 2, axis=0)),
        "rms_mrad": jnp.sqrt(jnp.mean(aux["rms_mrad"] ** 2, axis=0)),
        "max_mm": jnp.max(aux["max_mm"], axis=0),
        "diverged": jnp.any(aux["diverged"]),
        "diverged_at": jnp.min(aux["diverged_at"]),
        "saturated": jnp.sum(aux["saturated"]),
        "chatter_mA2": jnp.mean(aux["chatter_mA2"]),
        "terms": jax.tree.map(jnp.mean, aux["terms"]),
    }
    return jnp.mean(loss), out


__all__ = ["LossWeights", "tracking_loss", "windowed_loss", "windows", "window_starts", "start_states",
           "loss_from_trajectory", "errors_mm"]
