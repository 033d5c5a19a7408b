"""Monte Carlo over uncertain plants: a distribution per physical parameter, sampled ``Model``
batches, and the vmapped (and device-sharded) closed-loop evaluation of a gain set on them.

The uncertainty specification is the [montecarlo.params] table of a config (see
``DEFAULT_PARAMS``; the config keys: docs/usage.md). Each entry names one uncertain quantity and
its distribution:

    payload       body.payload_mass        absolute [kg]; support [0, ∞)
    P_s           hyd.P_s                  factor on the nominal supply pressure; > 0
    beta_e        hyd.beta_e               factor on the nominal bulk modulus; > 0
    V_t           hyd.V_t                  factor on the nominal line + chamber volume; > 0
    Cd_w          hyd.Cd_w                 factor on the nominal discharge coefficient × area gradient; > 0
    C_tm          hyd.C_tm                 factor on the nominal leakage; >= 0
    friction      nl.F_c and nl.F_s        one factor on both (keeps F_s >= F_c); >= 0
    dead_zone     nl.dead_zone             factor on the nominal dead band; >= 0
    hysteresis    nl.hysteresis            factor on the nominal valve hysteresis (loop width); >= 0
    threshold     nl.threshold             factor on the nominal valve threshold; >= 0 (a draw
                                           above the plant's hysteresis acts as the hysteresis)
    encoder_noise nl.encoder_noise         factor on the nominal encoder noise std; >= 0

Distributions (keys of one entry): ``dist = "uniform"`` (low, high), ``"truncnormal"`` (mean, std,
low, high: a normal truncated to [low, high]), ``"lognormal"`` (scale = σ of the log, median,
default 1 for factors; always positive), ``"none"`` (not sampled). ``per_joint = true`` draws
one independent value per joint (per-joint leaves only), else one value per plant for the whole
arm. Every draw is reproducible from the seed: parameter ``name`` of plant i uses
``fold_in(fold_in(key, crc32(name)), ...)``, so adding or removing a parameter does not change
the others' draws, and plant i's draws do not depend on N beyond i (vectorised per plant key).

Public API:
    parse_spec(table) -> Spec                       validate a [montecarlo] table (ValueError naming the key)
    sample_factors(spec, key, N, n) -> dict         name -> (N,) or (N, n) draws
    apply_factors(model, spec, factors) -> Model    batched Model (leading N on sampled leaves)
    sample_models(model, spec, key, N) -> Model     the two above
    batch_axes(model, spec) -> Model                vmap in_axes pytree: 0 on sampled leaves, None elsewhere
    plant_noise(key, K, sigma) -> (K, n)            encoder noise of one plant, as rollout(noise=) takes it
    plant_metrics(model, gains, ref, rcfg, key, noise) -> Metrics      one plant, streaming Table-1 errors
    batch_metrics(models, gains, q_d, p_d, keys, axes=, rcfg=) -> Metrics   B plants, vmapped, jit
    evaluate(models, axes, gains, ref, rcfg, keys, ...) -> dict     N plants, chunked, sharded
    summarise(per_plant, joint_names) -> dict       mean / median / p95 / worst, fractions, what stopped diverged plants
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import zlib
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.dynamics import tool_position
from hydrojax.metrics import cycle_init, cycle_threshold, cycle_update, cycle_verdict
from hydrojax.rollout import BLOCK, GUARDS, blocked_scan, control_period, describe_trip, initial_carry, pad_periods
from hydrojax.types import Model
from tuning import interrupt

# name -> (pytree path(s) in Model, per-joint leaf?, absolute?, lower bound of the support, strict?)
PARAMS = {
    "payload": ((("body", "payload_mass"),), False, True, 0.0, False),
    "P_s": ((("hyd", "P_s"),), False, False, 0.0, True),
    "beta_e": ((("hyd", "beta_e"),), True, False, 0.0, True),
    "V_t": ((("hyd", "V_t"),), True, False, 0.0, True),
    "Cd_w": ((("hyd", "Cd_w"),), True, False, 0.0, True),
    "C_tm": ((("hyd", "C_tm"),), True, False, 0.0, False),
    "friction": ((("nl", "F_c"), ("nl", "F_s")), True, False, 0.0, False),
    "dead_zone": ((("nl", "dead_zone"),), True, False, 0.0, False),
    "hysteresis": ((("nl", "hysteresis"),), True, False, 0.0, False),
    "threshold": ((("nl", "threshold"),), True, False, 0.0, False),
    "encoder_noise": ((("nl", "encoder_noise"),), True, False, 0.0, False),
}
UNITS = {"payload": "kg"}
# Plausibility bounds of an entry (beyond them a value is taken as a unit slip and refused):
MAX_FACTOR = 20.0  # a factor on a nominal value (1 = nominal)
MAX_PAYLOAD = 10000.0  # [kg] an absolute payload (the built-in arm is rated 250 kg)
MAX_LOG_SCALE = 3.0  # σ of the log of a lognormal entry (e^3 = 20×)

# The default uncertainty of the robustness study (factors relative to the nominal arm unless noted).
DEFAULT_PARAMS = {
    "payload": {"dist": "uniform", "low": 0.0, "high": 250.0},  # [kg] anything from empty to rated
    "P_s": {"dist": "truncnormal", "mean": 1.0, "std": 0.05, "low": 0.85, "high": 1.1},  # supply sag / setting
    "beta_e": {"dist": "lognormal", "scale": 0.3, "per_joint": True},  # entrained air, hose compliance
    "V_t": {"dist": "lognormal", "scale": 0.15, "per_joint": True},  # hose lengths, manifold
    "Cd_w": {"dist": "lognormal", "scale": 0.1, "per_joint": True},  # valve-to-valve spread
    "C_tm": {"dist": "lognormal", "scale": 0.5, "per_joint": True},  # wear: leakage spreads widely
    "friction": {"dist": "lognormal", "scale": 0.3, "per_joint": True},  # seals, temperature
    # the valve within its class's data sheets (hydrojax/arms/ARM.md, "Valve"): lap 0 .. 2 um,
    # hysteresis 0.3 .. 3 % (the catalogue maximum), threshold 0.05 .. 0.5 % (its maximum)
    "dead_zone": {"dist": "uniform", "low": 0.0, "high": 2.5, "per_joint": True},  # 0 .. 0.05 mA
    "hysteresis": {"dist": "uniform", "low": 0.3, "high": 3.0, "per_joint": True},  # 0.03 .. 0.3 mA
    "threshold": {"dist": "uniform", "low": 0.25, "high": 2.5, "per_joint": True},  # 0.005 .. 0.05 mA
    "encoder_noise": {"dist": "uniform", "low": 0.5, "high": 2.0},  # 0.5e-5 .. 2e-5 rad
}
DISTS = {
    "uniform": ("low", "high"),
    "truncnormal": ("mean", "std", "low", "high"),
    "lognormal": ("scale", "median"),
    "none": (),
}


Dtype = Literal["float64", "float32"]
DTYPES = get_args(Dtype)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A Monte Carlo study's settings ([montecarlo], ``hydrojax montecarlo``): ``n`` plants drawn
    with PRNG ``seed`` (plants and encoder noise), ``chunk`` plants per device per compiled call
    (throughput still rises past 100 on CPU), the first ``horizon``
    seconds of the task simulated (0: all of it), in ``dtype``, with each plant's encoder noise
    added to its measured positions (``encoder_noise``)."""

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


@dataclasses.dataclass(frozen=True)
class Dist:
    """One uncertain parameter: ``kind`` and its numbers; per_joint as in the module doc."""

    name: str
    kind: str
    args: tuple  # floats, in the order of DISTS[kind]
    per_joint: bool = False


@dataclasses.dataclass(frozen=True)
class Spec:
    """A validated uncertainty specification: the sampled parameters (``dists``, by name)."""

    dists: tuple  # of Dist, in PARAMS order, "none" dropped

    @property
    def names(self) -> tuple:
        return tuple(d.name for d in self.dists)


def _num(key, x):
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ValueError(f"{key}: expected a finite number, got {x!r}")
    return float(x)


def parse_dist(name: str, entry: dict, prefix: str = "montecarlo.params.") -> Dist:
    """Validate one entry of [montecarlo.params]; errors name the key and the reason."""
    where = f"{prefix}{name}"
    if name not in PARAMS:
        raise ValueError(f"{where}: unknown uncertain parameter (known: {', '.join(PARAMS)})")
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected a table like {{dist = \"uniform\", low = ..., high = ...}}, got {entry!r}")
    _, joint_leaf, absolute, lower, strict = PARAMS[name]
    kind = entry.get("dist")
    if kind not in DISTS:
        raise ValueError(f"{where}.dist: expected one of {sorted(DISTS)}, got {kind!r}")
    allowed = set(DISTS[kind]) | {"dist", "per_joint"}
    unknown = set(entry) - allowed
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)} for dist = {kind!r} (allowed: {sorted(allowed)})")
    per_joint = entry.get("per_joint", False)
    if not isinstance(per_joint, bool):
        raise ValueError(f"{where}.per_joint: expected true or false, got {per_joint!r}")
    if per_joint and not joint_leaf:
        raise ValueError(f"{where}.per_joint: {name} is one number for the whole arm, it cannot be per joint")
    what = "kg" if absolute else "(factor on the nominal value)"
    bound = f"> {lower:g}" if strict else f">= {lower:g}"
    below = (lambda x: x <= lower) if strict else (lambda x: x < lower)

    def need(k):
        if k not in entry:
            raise ValueError(f"{where}.{k}: required for dist = {kind!r}")
        return _num(f"{where}.{k}", entry[k])

    def plausible(k, x):
        """A factor (about 1 = nominal) that looks like an absolute value in some unit, or a
        payload that looks like grams: refused, naming the key."""
        if not absolute and x > MAX_FACTOR:
            raise ValueError(f"{where}.{k}: {x:g} is a factor on the nominal {name} (1 = nominal), and a factor above "
                             f"{MAX_FACTOR:g} looks like an absolute value (a unit slip, e.g. 210 for 210 bar or 1e9 "
                             f"for 1e9 Pa); write it relative to the nominal arm's value")
        if absolute and x > MAX_PAYLOAD:
            raise ValueError(f"{where}.{k}: {x:g} kg is implausible for a payload (above {MAX_PAYLOAD:g} kg): "
                             f"a unit slip (g for kg)?")
        return x

    if kind == "none":
        return Dist(name, kind, (), per_joint)
    if kind == "uniform":
        low, high = need("low"), need("high")
        if below(low):
            raise ValueError(f"{where}.low: the support of {name} must be {bound} {what}, got low = {low:g}")
        if not high >= low:
            raise ValueError(f"{where}.high: must be >= low ({low:g}), got {high:g}")
        plausible("high", high)
        return Dist(name, kind, (low, high), per_joint)
    if kind == "truncnormal":
        mean, std, low, high = need("mean"), need("std"), need("low"), need("high")
        if not std > 0:
            raise ValueError(f"{where}.std: must be > 0, got {std:g}")
        if below(low):
            raise ValueError(f"{where}.low: the support of {name} must be {bound} {what}, got low = {low:g}")
        if not high > low:
            raise ValueError(f"{where}.high: must be > low ({low:g}), got {high:g}")
        plausible("high", high)
        plausible("mean", mean)
        if not low <= mean <= high:
            raise ValueError(f"{where}.mean: must lie inside [low, high] = [{low:g}, {high:g}], got {mean:g} (a mean "
                             f"outside its bounds samples only the edge nearest to it)")
        return Dist(name, kind, (mean, std, low, high), per_joint)
    # lognormal: always positive
    scale = need("scale")
    if not scale >= 0:
        raise ValueError(f"{where}.scale: the σ of log({name}) must be >= 0, got {scale:g}")
    if "median" in entry:
        median = need("median")
    elif absolute:
        raise ValueError(f"{where}.median: required for dist = 'lognormal' on an absolute quantity [{UNITS[name]}]")
    else:
        median = 1.0
    if not median > 0:
        raise ValueError(f"{where}.median: must be > 0, got {median:g}")
    plausible("median", median)
    if scale > MAX_LOG_SCALE:
        raise ValueError(f"{where}.scale: {scale:g} is the σ of log({name}): above {MAX_LOG_SCALE:g} one σ spans more "
                         f"than a factor {math.exp(MAX_LOG_SCALE):.0f}; is it meant as a relative std (0.1 = 10 %)?")
    return Dist(name, kind, (scale, median), per_joint)


def parse_spec(params: dict, defaults: dict | None = DEFAULT_PARAMS, prefix: str = "montecarlo.params.") -> Spec:
    """A ``Spec`` from a [montecarlo.params] table: each entry replaces the default of that name
    (``dist = "none"`` switches one off); ``defaults=None`` takes only the given entries."""
    if not isinstance(params, dict):
        raise ValueError(f"{prefix.rstrip('.')}: expected a table, got {params!r}")
    for name in params:
        if name not in PARAMS:
            raise ValueError(f"{prefix}{name}: unknown uncertain parameter (known: {', '.join(PARAMS)})")
    table = dict(defaults or {})
    table.update(params)
    dists = tuple(parse_dist(name, table[name], prefix) for name in PARAMS if name in table)
    return Spec(dists=tuple(d for d in dists if d.kind != "none"))


def _name_key(key, name):
    return jax.random.fold_in(key, zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _draw_args(d: Dist) -> tuple:
    """The numbers ``_draw`` takes for ``d`` (host floats, the truncation bounds standardised here
    in double precision as before)."""
    if d.kind == "truncnormal":
        mean, std, low, high = d.args
        return (mean, std, low, high, (low - mean) / std, (high - mean) / std)
    return tuple(d.args)


def _draw(kind: str, args, key, shape, dtype):
    """One plant's draw of a ``kind`` distribution with the numbers ``args`` (``_draw_args``)."""
    if kind == "uniform":
        low, high = args
        return jax.random.uniform(key, shape, dtype, low, high)
    if kind == "truncnormal":
        mean, std, low, high, a, b = args
        z = jax.random.truncated_normal(key, a, b, shape, dtype)
        return jnp.clip(mean + std * z, low, high)  # clip: rounding at the ends only
    scale, median = args
    return median * jnp.exp(scale * jax.random.normal(key, shape, dtype))


def sample_factors(spec: Spec, key, N: int, n: int, dtype=None) -> dict:
    """Draws of every sampled parameter: name -> (N,) or, per joint, (N, n) arrays (traceable:
    ``key`` may be a traced key, e.g. ``fold_in(key, step)`` inside a loss).

    Plant i's draw of ``name`` comes from ``fold_in(name_key, i)``, so the first N' < N plants of
    a size-N sample are the size-N' sample. Factors are relative to the nominal value, except
    payload [kg]."""
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    bucket = max(256, 1 << (N - 1).bit_length())  # few distinct shapes, few compilations
    key = jnp.asarray(key)
    return {d.name: _draws(d.kind, _name_key(key, d.name), jnp.asarray(_draw_args(d), dtype), bucket,
                           (n,) if d.per_joint else (), dtype.name)[:N] for d in spec.dists}


@functools.partial(jax.jit, static_argnums=(0, 3, 4, 5))
def _draws(kind, key, args, N, shape, dtype):
    """(N, *shape) draws of one parameter, plant i's from ``fold_in(key, i)``. Compiled per kind and
    shape, the distribution's numbers ``args`` an argument, so that the parameters of one kind, and
    every spec, share a program. The ten default parameters as one program compiled in 13.4 s; as
    these four programs in 5.1 s, and another spec then in 0.4 s (2026-12-18, 2-core CPU). The
    draws are the same to the bit in float64; in float32 a truncated normal may differ in its
    last bit (XLA folded the constant bounds' erf before)."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(N))
    return jax.vmap(lambda kk: _draw(kind, args, kk, shape, jnp.dtype(dtype)))(keys)


def _get(model, path):
    x = model
    for p in path:
        x = getattr(x, p)
    return x


def _set(model, path, value):
    if len(path) == 1:
        return dataclasses.replace(model, **{path[0]: value})
    return dataclasses.replace(model, **{path[0]: _set(getattr(model, path[0]), path[1:], value)})


def apply_factors(model: Model, spec: Spec, factors: dict) -> Model:
    """The batched ``Model``: every sampled leaf gets a leading axis N (``factors`` from
    ``sample_factors``); the other leaves stay the nominal ones (vmap them with ``batch_axes``)."""
    for d in spec.dists:
        paths, joint_leaf, absolute, _, _ = PARAMS[d.name]
        f = jnp.asarray(factors[d.name])
        for path in paths:
            nominal = _get(model, path)
            if absolute:
                value = jnp.broadcast_to(f.astype(nominal.dtype).reshape(f.shape + (1,) * nominal.ndim), f.shape + nominal.shape)
            else:
                ff = f if d.per_joint or not joint_leaf else f[:, None]
                if not joint_leaf:
                    ff = ff.reshape(ff.shape + (1,) * nominal.ndim)
                value = (ff * nominal).astype(nominal.dtype)
            model = _set(model, path, value)
    return model


def sample_models(model: Model, spec: Spec, key, N: int) -> Model:
    """N perturbed copies of ``model`` (leading batch axis on the sampled leaves only), drawn from
    ``spec`` with the PRNG ``key``; reproducible from the key. vmap with ``batch_axes(model, spec)``."""
    return apply_factors(model, spec, sample_factors(spec, key, N, model.n, _get(model, ("hyd", "beta_e")).dtype))


def batch_axes(model: Model, spec: Spec) -> Model:
    """vmap ``in_axes`` for a sampled batch: a ``Model`` with 0 on the sampled leaves, None elsewhere."""
    axes = jax.tree.map(lambda _: None, model)
    for d in spec.dists:
        for path in PARAMS[d.name][0]:
            axes = _set(axes, path, 0)
    return axes


def plant_keys(key, N: int, start: int = 0):
    """(N, 2) uint32 noise keys of plants start..start+N−1 (independent of the chunking)."""
    k = jax.random.fold_in(key, 0x6E6F6973)  # "nois"
    return jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(start, start + N))


def _noise_row(key, k, sigma):
    return sigma * jax.random.normal(jax.random.fold_in(key, k), sigma.shape, sigma.dtype)


def plant_noise(key, K: int, sigma):
    """(K, n) [rad or m] encoder noise of one plant: row k is sigma · N(0, 1) from fold_in(key, k),
    the same numbers ``plant_metrics`` draws on the fly (pass to ``rollout(..., noise=)``)."""
    return jax.vmap(lambda k: _noise_row(key, k, sigma))(jnp.arange(K))


class Metrics(NamedTuple):
    """Per plant (a batch adds a leading axis): Table-1 errors in mm, as ``hydrojax.metrics.table1``."""

    rms: jax.Array  # (3,) [mm] RMS tool error X, Y, Z over the K periods
    max: jax.Array  # (3,) [mm] max |tool error| X, Y, Z
    saturated: jax.Array  # () int, periods with any joint's current at the limit
    diverged: jax.Array  # () bool
    diverged_at: jax.Array  # () int, first diverged period or K
    tripped: jax.Array  # (len(rollout.GUARDS), n) bool: guard × joint of the first diverged period
    joint_max: jax.Array  # (n,) [rad or m] max |q_d − q| per joint (the tracking-error guard's measure, exact encoder)
    cycles: object = None  # hydrojax.metrics.CycleStats of the joint error (limit cycle or divergence)


def plant_metrics(model: Model, gains, q_d, p_d, rcfg, key, noise: bool = True) -> Metrics:
    """One closed-loop run reduced on the fly to Table-1 metrics (nothing of size K is stored).

    The same periods as ``hydrojax.rollout.rollout`` (it scans the same ``control_period``), so the
    result equals ``metrics.table1(rollout(model, gains, q_d, rcfg, plant_noise(key, K, σ)))``
    up to rounding. q_d: (K+1, n), p_d: (K+1, 3) [m] reference; key: this plant's noise key;
    noise: static, False for noise-free measurements. Diverged plants report NaN errors.
    """
    K = q_d.shape[0] - 1
    carry = initial_carry(model, gains, q_d[0], rcfg)
    sigma = model.nl.encoder_noise
    z3 = jnp.zeros(3, q_d.dtype)

    thr = cycle_threshold(model)

    def period(c, x):
        carry, sq, mx, sat, first, jmx, cyc = c
        k, qd_k, pd_next, qd_next = x
        w = _noise_row(key, k, sigma) if noise else jnp.zeros_like(qd_k)
        carry, (q, _, _, _, s, _) = control_period(model, gains, rcfg, carry, qd_k, w)
        e = (tool_position(model, q) - pd_next) * 1e3
        first = jnp.where(carry.diverged & (first == K), k, first)
        new = (carry, sq + e * e, jnp.maximum(mx, jnp.abs(e)), sat + jnp.any(s).astype(jnp.int32), first,
               jnp.maximum(jmx, jnp.abs(qd_next - q)), cycle_update(cyc, k, qd_next - q, K, rcfg.L, thr))
        return jax.tree.map(lambda a, b: jnp.where(k < K, a, b), new, c), None  # padded periods: no-ops

    init = (carry, z3, z3, jnp.zeros((), jnp.int32), jnp.asarray(K, jnp.int32), jnp.zeros_like(q_d[0]),
            cycle_init(q_d.shape[1], q_d.dtype))
    # blocked: the innermost loop reads small slices of the reference (see rollout.BLOCK), padded
    # to whole blocks (one copy of the period in the program, as in the rollout)
    xs = pad_periods((q_d[:-1], p_d[1:], q_d[1:]), BLOCK)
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
def batch_metrics(models, gains, q_d, p_d, keys, *, axes: Model, rcfg, noise: bool = True, out_sharding=None) -> Metrics:
    """``plant_metrics`` of a batch of B plants, vmapped: models batched by ``axes`` (a ``Model``
    with 0 on the batched leaves, None elsewhere; hashable, so a static argument), gains and
    reference shared, keys (B, 2). Compiled once per (axes, loop config, noise, shapes).
    out_sharding: optional sharding of every output (the inputs' shardings are the arrays'
    own: place them with ``jax.device_put`` or ``_put``)."""
    out = jax.vmap(lambda m, k: plant_metrics(m, gains, q_d, p_d, rcfg, k, noise), in_axes=(axes, 0))(models, keys)
    if out_sharding is not None:
        out = jax.tree.map(lambda o: jax.lax.with_sharding_constraint(o, out_sharding), out)
    return out


def _slice_batch(models: Model, axes: Model, lo: int, hi: int, pad_to: int):
    """Plants lo..hi−1 of the batch, padded to ``pad_to`` by repeating the last one (numpy)."""

    def take(x, ax):
        if ax is None:
            return x
        x = np.asarray(x)[lo:hi]
        if x.shape[0] < pad_to:
            x = np.concatenate([x, np.repeat(x[-1:], pad_to - x.shape[0], axis=0)])
        return x

    return jax.tree.map(take, models, axes, is_leaf=lambda x: x is None)


def device_mesh(devices=None):
    """A 1-D ``jax.sharding.Mesh`` named 'plants' over ``devices`` (default: all, every host)."""
    devices = jax.devices() if devices is None else devices
    return jax.sharding.Mesh(np.asarray(devices), ("plants",))


def _put(x, sharding):
    """A host array as a global jax.Array with ``sharding`` (works with several processes:
    every process holds the same full host array and supplies its own devices' shards)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _fetch(x):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def evaluate(models: Model, axes: Model, gains, q_d, p_d, rcfg, keys, *, chunk: int = 64, mesh=None,
             noise: bool = True, progress=None) -> dict:
    """Metrics of N sampled plants under one gain set, ``chunk`` plants per compiled call.

    models: batched ``Model`` (leading N on the leaves where ``axes`` is 0); gains: ``Gains``
    (n,) each, shared; q_d (K+1, n), p_d (K+1, 3) the reference; keys: (N, 2) noise keys
    (``plant_keys``). mesh: a 1-D ``Mesh`` ('plants') to split each chunk over its devices (the
    chunk is rounded up to a multiple of the device count), or None for the default device.
    progress: optional callable(done, N, seconds) after each chunk.
    Returns numpy arrays: rms (N, 3), max (N, 3) [mm], saturated (N,), diverged (N,),
    diverged_at (N,), tripped (N, len(GUARDS), n) (``hydrojax.rollout.describe_trip``), joint_max
    (N, n) [rad or m] (NaN where diverged), plus 'compile_s' and 'run_s' (wall time of the first and later chunks).
    Ctrl-C under ``tuning.interrupt.watching()`` stops after the finished chunks: the arrays then
    hold the first 'plants_done' < N plants and 'interrupted' is True.
    """
    keys = np.asarray(keys)
    N = keys.shape[0]
    nd = 1 if mesh is None else mesh.devices.size
    chunk = min(chunk, -(-N // nd) * nd)
    chunk = -(-chunk // nd) * nd  # a multiple of the device count
    if mesh is not None:
        P = jax.sharding.PartitionSpec
        batched = jax.sharding.NamedSharding(mesh, P("plants"))
        repl = jax.sharding.NamedSharding(mesh, P())
        m_sh = jax.tree.map(lambda ax: repl if ax is None else batched, axes, is_leaf=lambda x: x is None)
        fn = functools.partial(batch_metrics, axes=axes, rcfg=rcfg, noise=noise, out_sharding=batched)
        shared = (jax.tree.map(lambda x: _put(x, repl), gains), _put(q_d, repl), _put(p_d, repl))
    else:
        fn = functools.partial(batch_metrics, axes=axes, rcfg=rcfg, noise=noise)
        shared = (gains, q_d, p_d)
    out = {f: [] for f in Metrics._fields}
    t_first = t_rest = 0.0
    interrupted = False
    for lo in range(0, N, chunk):
        hi = min(lo + chunk, N)
        if interrupt.requested():  # Ctrl-C under interrupt.watching(): keep the finished chunks
            interrupted = True
            break
        t0 = time.perf_counter()
        try:
            with interrupt.abortable():
                mb = _slice_batch(models, axes, lo, hi, chunk)
                kb = _slice_batch(keys, 0, lo, hi, chunk)
                if mesh is not None:
                    mb = jax.tree.map(_put, mb, m_sh)
                    kb = _put(kb, batched)
                res = fn(mb, *shared, kb)
                res = jax.tree.map(_fetch, res)
        except KeyboardInterrupt:
            interrupted = True
            break
        for f in Metrics._fields:
            out[f].append(jax.tree.map(lambda x: x[: hi - lo], getattr(res, f)))
        dt = time.perf_counter() - t0
        if lo == 0:
            t_first = dt
        else:
            t_rest += dt
        if progress is not None:
            progress(hi, N, dt)
    empty = {"rms": (0, 3), "max": (0, 3), "tripped": (0, len(GUARDS), 0), "joint_max": (0, 0)}
    cyc = out.pop("cycles")
    result = {f: np.concatenate(v) if v else np.zeros(empty.get(f, (0,))) for f, v in out.items()}
    K = q_d.shape[0] - 1
    thr = np.asarray(cycle_threshold(models))
    names = list(models.body.joint_names)
    cyc = jax.tree.map(lambda *xs: np.concatenate(xs), *cyc) if cyc else None
    result["behaviour"] = [
        cycle_verdict(jax.tree.map(lambda x, i=i: x[i], cyc), K, rcfg.L, thr[i] if thr.ndim == 2 else thr,
                      bool(result["diverged"][i]), describe_trip(result["tripped"][i], names), rcfg.e_guard, names)
        for i in range(result["diverged"].shape[0])]
    result["interrupted"] = interrupted
    result["plants_done"] = int(result["diverged"].shape[0])
    result["compile_s"] = t_first
    result["run_s"] = t_rest
    result["chunk"] = chunk
    return result


def summarise(res: dict, joint_names=None, e_guard=None) -> dict:
    """Summaries over plants of ``evaluate``'s output: per axis and statistic (rms / max) the mean,
    median, p95 and worst over the plants that did not diverge, the fractions of all plants whose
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
    for stat in ("rms", "max"):
        e = np.asarray(res[stat])[ok]
        out[stat] = {}
        for j, a in enumerate("xyz"):
            col = e[:, j]
            out[stat][a] = (
                {"mean": float(col.mean()), "median": float(np.median(col)),
                 "p95": float(np.percentile(col, 95)), "worst": float(col.max())}
                if col.size else {"mean": None, "median": None, "p95": None, "worst": None}
            )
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
