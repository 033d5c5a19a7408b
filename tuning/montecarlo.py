"""Monte Carlo over uncertain plants: a gain set evaluated on a batch of sampled plants
(``tuning.plants``), closed loop (streaming Table-1 metrics, vmapped, chunked and sharded over
devices) and linearised (the stability certificate of each plant), and the summaries over plants.

Public API:
    StudyConfig                                     the [montecarlo] settings of a study
    plant_metrics(model, gains, q_d, p_d, rcfg, key, noise) -> Metrics     one plant, streaming Table-1 errors
    batch_metrics(models, gains, q_d, p_d, ff, keys, axes=, rcfg=) -> Metrics  B plants, vmapped, jit
    evaluate(models, axes, gains, q_d, p_d, rcfg, keys, ...) -> dict       N plants, chunked, sharded
    summarise(per_plant, joint_names) -> dict       mean / median / p95 / p99 / worst (and 3-D), fractions, what stopped diverged plants
    cast(tree, dtype) -> tree                       every floating-point leaf in dtype (a float32 study's closed loop)
    plants_rho_max(models, axes, gains, q_d, cfg) -> (N,)                  worst spectral radius of each plant
    plants_rho_and_rate(models, axes, gains, q_d, cfg) -> ((N,), (N,))     and its stretch rate
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.analysis import stability
from hydrojax.dynamics import tool_position
from hydrojax.analysis.metrics import cycle_init, cycle_threshold, cycle_update, cycle_verdict
from hydrojax.rollout import (BLOCK, GUARDS, blocked_scan, control_period, describe_trip, feedforward_currents,
                             initial_carry, pad_periods)
from hydrojax.sensors import noise_row
from hydrojax.types import Model
from tuning import plants


Dtype = Literal["float64", "float32"]
DTYPES = get_args(Dtype)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A Monte Carlo study's settings ([montecarlo], ``hydrojax montecarlo``): ``n`` plants drawn
    with PRNG ``seed`` (plants and encoder noise), ``chunk`` plants per device per compiled call
    (throughput still rises past 100 on CPU), the first ``horizon``
    seconds of the task simulated (0: all of it), the plants' closed loop in ``dtype`` (float32:
    the float64 plants, reference and noise rounded to float32 and run by the compensated float32
    rollout, ``hydrojax.rollout.compensates``), with each plant's encoder noise added to its
    measured positions (``encoder_noise``)."""

    seed: int = 0
    n: int = 1024
    chunk: int = 128
    horizon: float = 0.0
    dtype: Dtype = "float64"
    encoder_noise: bool = True

    def __post_init__(self):
        checks = (("seed", self.seed >= 0, "must be >= 0"), ("n", self.n >= 1, "must be >= 1 plant"),
                  ("chunk", self.chunk >= 1, "must be >= 1 plant"),
                  ("horizon", self.horizon >= 0, "must be >= 0 s (0: the whole task)"),
                  ("dtype", self.dtype in DTYPES, f"must be one of {', '.join(map(repr, DTYPES))}"),
                  ("encoder_noise", isinstance(self.encoder_noise, bool), "must be true or false"))
        for name, ok, what in checks:
            if not ok:
                raise ValueError(f"{name}: {what}, got {getattr(self, name)!r}")


class Metrics(NamedTuple):
    """Per plant (a batch adds a leading axis): Table-1 errors in mm, as ``hydrojax.analysis.metrics.table1``."""

    rms: jax.Array  # (3,) [mm] RMS tool error X, Y, Z over the K periods
    max: jax.Array  # (3,) [mm] max |tool error| X, Y, Z
    saturated: jax.Array  # () int, periods with any joint's current at the limit
    diverged: jax.Array  # () bool
    diverged_at: jax.Array  # () int, first diverged period or K
    tripped: jax.Array  # (len(rollout.GUARDS), n) bool: guard × joint of the first diverged period
    joint_max: jax.Array  # (n,) [rad or m] max |q_d − q| per joint (the tracking-error guard's measure, exact encoder)
    cycles: object = None  # hydrojax.analysis.metrics.CycleStats of the joint error (limit cycle or divergence)


def plant_metrics(model: Model, gains, q_d, *, p_d, rcfg, key, noise: bool = True, ff=None) -> Metrics:
    """One closed-loop run reduced on the fly to Table-1 metrics (nothing of size K is stored).

    The same periods as ``hydrojax.rollout.rollout`` (it scans the same ``control_period``), so the
    result equals ``metrics.table1(rollout(model, gains, q_d, rcfg, sensors.noise(key, K, σ)))``
    up to rounding. q_d: (K+1, n), p_d: (K+1, 3) [m] reference; key: this plant's noise key;
    noise: static, False for noise-free measurements. ff: the (K, n) feed-forward basis of the
    nominal plant (``hydrojax.rollout.feedforward_currents``; None: computed from q_d and this
    ``model``, right for 'velocity' and for the nominal plant). Diverged plants report NaN errors.
    """
    K = q_d.shape[0] - 1
    u_ff = feedforward_currents(model, gains, q_d, cfg=rcfg, ff=ff)
    carry = initial_carry(model, gains, q_d[0], cfg=rcfg, u_ff0=None if u_ff is None else u_ff[0])
    sigma = model.nl.encoder_noise
    z3 = jnp.zeros(3, q_d.dtype)

    thr = cycle_threshold(model)

    def period(c, x):
        carry, sq, mx, sat, first, jmx, cyc = c
        k, qd_k, pd_next, qd_next = x[:4]
        w = noise_row(key, k, sigma) if noise else jnp.zeros_like(qd_k)
        carry, (q, _, _, _, s, _) = control_period(model, gains, rcfg, carry, qd_k, w, None if u_ff is None else x[4])
        e = (tool_position(model, q) - pd_next) * 1e3
        first = jnp.where(carry.diverged & (first == K), k, first)
        new = (carry, sq + e * e, jnp.maximum(mx, jnp.abs(e)), sat + jnp.any(s).astype(jnp.int32), first,
               jnp.maximum(jmx, jnp.abs(qd_next - q)), cycle_update(cyc, k, qd_next - q, K=K, L=rcfg.L, threshold=thr))
        return jax.tree.map(lambda a, b: jnp.where(k < K, a, b), new, c), None  # padded periods: no-ops

    init = (carry, z3, z3, jnp.zeros((), jnp.int32), jnp.asarray(K, jnp.int32), jnp.zeros_like(q_d[0]),
            cycle_init(q_d.shape[1], q_d.dtype))
    # blocked: the innermost loop reads small slices of the reference (see rollout.BLOCK), padded
    # to whole blocks (one copy of the period in the program, as in the rollout)
    xs = pad_periods((q_d[:-1], p_d[1:], q_d[1:]) + (() if u_ff is None else (u_ff,)), BLOCK)
    ks = jnp.arange(xs[0].shape[0], dtype=jnp.int32)
    (carry, sq, mx, sat, first, jmx, cyc), _ = blocked_scan(period, init, (ks, *xs))
    bad = carry.diverged
    nan = jnp.full(3, jnp.nan, q_d.dtype)
    return Metrics(
        rms=jnp.where(bad, nan, jnp.sqrt(sq / K)), max=jnp.where(bad, nan, mx),
        saturated=sat, diverged=bad, diverged_at=first, tripped=carry.tripped,
        joint_max=jnp.where(bad, jnp.full_like(jmx, jnp.nan), jmx), cycles=cyc,
    )


@functools.partial(jax.jit, static_argnames=("axes", "rcfg", "noise", "out_sharding"))
def batch_metrics(models, gains, q_d, p_d, ff, keys, *, axes: Model, rcfg, noise: bool = True, out_sharding=None) -> Metrics:
    """``plant_metrics`` of a batch of B plants, vmapped: models batched by ``axes`` (a ``Model``
    with 0 on the batched leaves, None elsewhere; hashable, so a static argument), gains and
    reference and the feed-forward basis ff ((K, n) or None) shared, keys (B, 2). Compiled once
    per (axes, loop config, noise, shapes).
    out_sharding: optional sharding of every output (the inputs' shardings are the arrays'
    own: ``tuning.plants.map_plants`` places them)."""
    out = jax.vmap(lambda m, k: plant_metrics(m, gains, q_d, p_d=p_d, rcfg=rcfg, key=k, noise=noise, ff=ff), in_axes=(axes, 0))(models, keys)
    if out_sharding is not None:
        out = jax.tree.map(lambda o: jax.lax.with_sharding_constraint(o, out_sharding), out)
    return out


def evaluate(models: Model, axes: Model, gains, q_d, p_d, rcfg, keys, *, chunk: int = 64, mesh=None,
             noise: bool = True, progress=None, ff=None) -> dict:
    """Metrics of N sampled plants under one gain set, ``chunk`` plants per compiled call
    (``tuning.plants.map_plants`` of ``batch_metrics``).

    models: batched ``Model`` (leading N on the leaves where ``axes`` is 0); gains: ``Gains``
    (n,) each, shared; q_d (K+1, n), p_d (K+1, 3) the reference; keys: (N, 2) noise keys
    (``tuning.plants.plant_keys``). mesh: a 1-D ``Mesh`` ('plants') to split each chunk over its
    devices (the chunk is rounded up to a multiple of the device count), or None for the default
    device. progress: optional callable(done, N, seconds) after each chunk. ff: the (K, n)
    feed-forward basis of the NOMINAL plant when ``rcfg.feedforward`` is 'model'
    (``hydrojax.controllers.feedforward.basis``; the controller knows the nominal plant only).
    Returns numpy arrays: rms (N, 3), max (N, 3) [mm], saturated (N,), diverged (N,),
    diverged_at (N,), tripped (N, len(GUARDS), n) (``hydrojax.rollout.describe_trip``), joint_max
    (N, n) [rad or m] (NaN where diverged), plus 'compile_s' and 'run_s' (wall time of the first and later chunks).
    Ctrl-C under ``tuning.interrupt.watching()`` stops after the finished chunks: the arrays then
    hold the first 'plants_done' < N plants and 'interrupted' is True.
    """
    fn = functools.partial(batch_metrics, axes=axes, rcfg=rcfg, noise=noise, out_sharding=plants.plant_sharding(mesh))
    run = plants.map_plants(fn, models, axes, np.asarray(keys), chunk=chunk, shared=(gains, q_d, p_d, ff), mesh=mesh,
                            interruptible=True, progress=progress)
    empty = {"rms": (0, 3), "max": (0, 3), "tripped": (0, len(GUARDS), 0), "joint_max": (0, 0)}
    got = run.out
    result = {f: getattr(got, f) if got is not None else np.zeros(empty.get(f, (0,)))
              for f in Metrics._fields if f != "cycles"}
    K = q_d.shape[0] - 1
    thr = np.asarray(cycle_threshold(models))
    names = list(models.body.joint_names)
    cyc = None if got is None else got.cycles
    result["behaviour"] = [
        cycle_verdict(jax.tree.map(lambda x, i=i: x[i], cyc), K, rcfg.L, threshold=thr[i] if thr.ndim == 2 else thr,
                      diverged=bool(result["diverged"][i]), diverged_by=describe_trip(result["tripped"][i], names), e_guard=rcfg.e_guard, joint_names=names,
                      saturated=int(result["saturated"][i]))
        for i in range(result["diverged"].shape[0])]
    result["interrupted"] = run.interrupted
    result["plants_done"] = int(result["diverged"].shape[0])
    result["compile_s"] = run.compile_s
    result["run_s"] = run.run_s
    result["chunk"] = run.chunk
    return result


def summarise(res: dict, joint_names=None, e_guard=None) -> dict:
    """Summaries over plants of ``evaluate``'s output: per axis and statistic (rms / max) the mean,
    median, p95, p99 and worst over the plants that did not diverge (and the same of each plant's
    3-D RMS error, 'rms' '3d', and of its largest axis's max error, 'max' 'any'), the fractions of all plants whose
    max error (largest axis) is under 1 mm and under 2 mm (a diverged plant counts as over), the
    fraction diverged, the mean saturated periods and, with ``evaluate``'s 'tripped', the diverged
    plants counted by what stopped them ('diverged_by': {"tracking error on J5": 1, ...}). With
    'joint_max': per joint the median, p99 and worst of the max joint error over the plants that
    did not diverge ('joint_max', lists (n,) [rad or m]) and, given the tracking-error guard
    ``e_guard`` [rad or m], 'guard_use_worst': the largest of them as a fraction of it (how near
    the closest plant that did not diverge came to being flagged)."""
    div = np.asarray(res["diverged"], bool)
    ok = ~div
    out = {"plants": int(div.size), "diverged_fraction": float(div.mean()) if div.size else 0.0}
    def stats(col):
        if not col.size:
            return {"mean": None, "median": None, "p95": None, "p99": None, "worst": None}
        return {"mean": float(col.mean()), "median": float(np.median(col)), "p95": float(np.percentile(col, 95)),
                "p99": float(np.percentile(col, 99)), "worst": float(col.max())}

    for stat in ("rms", "max"):
        e = np.asarray(res[stat])[ok]
        out[stat] = {a: stats(e[:, j]) for j, a in enumerate("xyz")}
    # the 3-D RMS error sqrt(RMS_x² + RMS_y² + RMS_z²) and the largest axis's max error of each plant
    out["rms"]["3d"] = stats(np.sqrt(np.sum(np.asarray(res["rms"])[ok] ** 2, axis=1)))
    out["max"]["any"] = stats(np.max(np.asarray(res["max"])[ok], axis=1))
    worst_axis = np.where(div, np.inf, np.nanmax(np.where(div[:, None], 0.0, np.asarray(res["max"])), axis=1)) if div.size else np.zeros(0)
    out["frac_max_under_1mm"] = float(np.mean(worst_axis < 1.0)) if div.size else 0.0
    out["frac_max_under_2mm"] = float(np.mean(worst_axis < 2.0)) if div.size else 0.0
    out["saturated_periods_mean"] = float(np.mean(res["saturated"])) if div.size else 0.0
    jm = np.asarray(res["joint_max"])[ok] if "joint_max" in res else np.zeros((0, 0))
    if jm.size:
        out["joint_max"] = {"median": np.median(jm, axis=0).tolist(), "p99": np.percentile(jm, 99, axis=0).tolist(),
                            "worst": jm.max(axis=0).tolist()}
        if e_guard is not None:
            out["guard_use_worst"] = float(jm.max() / e_guard)
    if "behaviour" in res:
        v = [b["verdict"] for b in res["behaviour"]]
        out["verdicts"] = {k: v.count(k) for k in ("tracks", "limit cycle", "diverged")}
        out["limit_cycle_fraction"] = float(v.count("limit cycle") / len(v)) if v else 0.0
    if "tripped" in res:
        why = [describe_trip(t, joint_names) for t, d in zip(np.asarray(res["tripped"]), div) if d]
        out["diverged_by"] = {w: why.count(w) for w in sorted(set(why), key=lambda w: -why.count(w))}
    return out


def cast(tree, dtype):
    """``tree`` (any pytree) with every floating-point leaf in ``dtype``; other leaves unchanged."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)


# --- the stability certificate of each plant (``hydrojax.analysis.stability``, vmapped) --------------------

def plants_rho_max(models, axes, gains, q_d, cfg, n_points: int = 32, chunk: int = 64) -> np.ndarray:
    """(N,) worst spectral radius along q_d (K+1, n) of each of N sampled plants
    (``hydrojax.analysis.stability.plant_rho_max``, each plant at its own ``n_points`` operating points),
    ``chunk`` plants per compiled call. Host-side."""
    fn = functools.partial(_batched_rho, axes=axes, cfg=cfg, n_points=n_points)
    return plants.map_plants(fn, models, axes, chunk=chunk, shared=(gains, q_d)).out


def plants_rho_and_rate(models, axes, gains, *, q_d, cfg, n_points: int = 32, chunk: int = 64):
    """((N,) worst spectral radius, (N,) ``stretch_rate``) over q_d (K+1, n) of each of N sampled
    plants, both verdicts from one batch of Jacobians per plant
    (``hydrojax.analysis.stability.plant_rho_and_rate``; as ``plants_rho_max`` otherwise). Host-side."""
    fn = functools.partial(_batched_rho_and_rate, axes=axes, cfg=cfg, n_points=n_points)
    return plants.map_plants(fn, models, axes, chunk=chunk, shared=(gains, q_d)).out


@functools.partial(jax.jit, static_argnames=("axes", "cfg", "n_points"))
def _batched_rho(models, gains, q_d, *, axes, cfg, n_points):
    """(B,) ``stability.plant_rho_max`` of a batch of plants (vmap axes ``axes``, a static argument)."""
    return jax.vmap(lambda m: stability.plant_rho_max(m, gains, q_d, cfg=cfg, n_points=n_points), in_axes=(axes,))(models)


@functools.partial(jax.jit, static_argnames=("axes", "cfg", "n_points"))
def _batched_rho_and_rate(models, gains, q_d, *, axes, cfg, n_points):
    """((B,), (B,)) ``stability.plant_rho_and_rate`` of a batch of plants."""
    return jax.vmap(lambda m: stability.plant_rho_and_rate(m, gains, q_d, cfg=cfg, n_points=n_points), in_axes=(axes,))(models)
