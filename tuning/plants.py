"""The batch of sampled plants: a distribution per uncertain physical parameter, reproducible
draws, the batched ``Model`` and its vmap axes, plant i of a batch, and one chunked, sharded,
interruptible map over the plants (Monte Carlo, the stability certificate over plants, robust
tuning and identification all use it).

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

A batch of N plants is a ``Model`` whose sampled leaves have a leading axis N and whose other
leaves are the nominal ones, with its vmap ``in_axes`` (``batch_axes``: a ``Model`` of 0 and
None). Single-plant code (``hydrojax``) is batched with ``jax.vmap(f, in_axes=(axes, ...))``
and run over N plants by ``map_plants``.

Public API:
    parse_spec(table) -> Spec                       validate a [montecarlo] table (ValueError naming the key)
    sample_factors(spec, key, N, n) -> dict         name -> (N,) or (N, n) draws
    apply_factors(model, spec, factors) -> Model    batched Model (leading N on sampled leaves)
    sample_models(model, spec, key, N) -> Model     the two above
    batch_axes(model, spec) -> Model                vmap in_axes pytree: 0 on sampled leaves, None elsewhere
    plant_keys(key, N) -> (N, 2)                    per-plant encoder-noise keys (``hydrojax.sensors.noise``)
    sample(model, spec, key, N) -> Sample           all four: factors, models, axes, noise keys (what a study draws)
    n_plants(models, axes), plant_at(models, axes, i)   N of a batch, and its plant i as one Model
    get_leaf(model, path), set_leaf(model, path, x)     a Model leaf by its path ("hyd", "beta_e")
    device_mesh(devices) -> Mesh                    the 1-D mesh 'plants' that map_plants splits a chunk over
    map_plants(fn, models, axes, *batched, chunk=, ...) -> Mapped   fn over N plants, chunked, sharded, interruptible
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
import zlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
    # hysteresis log-normal about 0.8 % with the catalogue maximum 3 % at the 99th percentile
    # (ln(3/0.8) = 2.326 σ: σ = 0.568; most valves in service sit well inside the maximum, a worn
    # one near it), threshold 0.05 .. 0.5 % (its maximum)
    "dead_zone": {"dist": "uniform", "low": 0.0, "high": 2.5, "per_joint": True},  # 0 .. 0.05 mA
    "hysteresis": {"dist": "lognormal", "scale": 0.568, "median": 0.8, "per_joint": True},  # median 0.08 mA, p99 0.3 mA
    "threshold": {"dist": "uniform", "low": 0.25, "high": 2.5, "per_joint": True},  # 0.005 .. 0.05 mA
    "encoder_noise": {"dist": "uniform", "low": 0.5, "high": 2.0},  # 0.5e-5 .. 2e-5 rad
}
DISTS = {
    "uniform": ("low", "high"),
    "truncnormal": ("mean", "std", "low", "high"),
    "lognormal": ("scale", "median"),
    "none": (),
}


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


def sample_factors(spec: Spec, key, N: int, *, n: int, dtype=None) -> dict:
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
    every spec, share a program (compiling all the parameters as one program took several times
    longer, and again for every spec). The draws are the same to the bit in float64; in float32 a
    truncated normal may differ in its last bit (XLA folded the constant bounds' erf before)."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(N))
    return jax.vmap(lambda kk: _draw(kind, args, kk, shape, jnp.dtype(dtype)))(keys)



def get_leaf(model, path):
    """The leaf of ``model`` at ``path`` (a tuple of field names, e.g. ("hyd", "beta_e"))."""
    x = model
    for p in path:
        x = getattr(x, p)
    return x


def set_leaf(model, path, value):
    """``model`` with the leaf at ``path`` replaced by ``value``."""
    if len(path) == 1:
        return dataclasses.replace(model, **{path[0]: value})
    return dataclasses.replace(model, **{path[0]: set_leaf(getattr(model, path[0]), path[1:], value)})


def apply_factors(model: Model, spec: Spec, factors: dict) -> Model:
    """The batched ``Model``: every sampled leaf gets a leading axis N (``factors`` from
    ``sample_factors``); the other leaves stay the nominal ones (vmap them with ``batch_axes``)."""
    for d in spec.dists:
        paths, joint_leaf, absolute, _, _ = PARAMS[d.name]
        f = jnp.asarray(factors[d.name])
        for path in paths:
            nominal = get_leaf(model, path)
            if absolute:
                value = jnp.broadcast_to(f.astype(nominal.dtype).reshape(f.shape + (1,) * nominal.ndim), f.shape + nominal.shape)
            else:
                ff = f if d.per_joint or not joint_leaf else f[:, None]
                if not joint_leaf:
                    ff = ff.reshape(ff.shape + (1,) * nominal.ndim)
                value = (ff * nominal).astype(nominal.dtype)
            model = set_leaf(model, path, value)
    return model


def sample_models(model: Model, spec: Spec, key, *, N: int) -> Model:
    """N perturbed copies of ``model`` (leading batch axis on the sampled leaves only), drawn from
    ``spec`` with the PRNG ``key``; reproducible from the key. vmap with ``batch_axes(model, spec)``."""
    return apply_factors(model, spec, sample_factors(spec, key, N, n=model.n, dtype=get_leaf(model, ("hyd", "beta_e")).dtype))


class Sample(NamedTuple):
    """N sampled plants, as every study of many plants uses them: ``factors`` (``sample_factors``:
    name -> (N,) or (N, n)), ``models`` (``apply_factors``), their vmap ``axes`` (``batch_axes``)
    and per-plant noise ``keys`` (N, 2) (``plant_keys``)."""
    factors: dict
    models: Model
    axes: Model
    keys: jax.Array


def sample(model: Model, spec: Spec, key, *, N: int, noise_key=None, dtype=None) -> Sample:
    """Plants 0..N−1 of ``spec`` drawn with ``key`` (the plants of ``sample_models(model, spec,
    key, N)``) and their noise keys from ``noise_key`` (default: ``key``); ``dtype`` of the
    draws, default that of the model."""
    dtype = get_leaf(model, ("hyd", "beta_e")).dtype if dtype is None else dtype
    factors = sample_factors(spec, key, N, n=model.n, dtype=dtype)
    return Sample(factors, apply_factors(model, spec, factors), batch_axes(model, spec),
                  plant_keys(key if noise_key is None else noise_key, N))


def batch_axes(model: Model, spec: Spec) -> Model:
    """vmap ``in_axes`` for a sampled batch: a ``Model`` with 0 on the sampled leaves, None elsewhere."""
    axes = jax.tree.map(lambda _: None, model)
    for d in spec.dists:
        for path in PARAMS[d.name][0]:
            axes = set_leaf(axes, path, 0)
    return axes


def plant_keys(key, N: int, start: int = 0):
    """(N, 2) uint32 noise keys of plants start..start+N−1 (independent of the chunking)."""
    k = jax.random.fold_in(key, 0x6E6F6973)  # "nois"
    return jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(start, start + N))


# --- a batch of plants, and one map over it ------------------------------------------------------

def _leaf_axes(axes, tree):
    """``axes`` (a prefix of ``tree``: a ``Model`` of 0 and None, or 0 for every leaf) spelled
    out to the leaves of ``tree``, as a list in ``jax.tree.leaves`` order."""
    full = jax.tree.map(lambda a, sub: jax.tree.map(lambda _: a, sub), axes, tree, is_leaf=lambda x: x is None)
    return jax.tree.leaves(full, is_leaf=lambda x: x is None)


def n_plants(models, axes) -> int:
    """N of a sampled batch of plants (the leading axis of its batched leaves, vmap axes ``axes``);
    ValueError when no leaf is batched."""
    sizes = {np.shape(x)[0] for x, a in zip(jax.tree.leaves(models), _leaf_axes(axes, models)) if a == 0}
    if len(sizes) != 1:
        raise ValueError(f"a batch of plants has one leading size on its batched leaves, got {sorted(sizes) or 'none'}")
    return sizes.pop()


def plant_at(models, axes, i: int) -> Model:
    """Plant i of a sampled batch (``axes`` as ``batch_axes``): one ``Model``."""
    return jax.tree.map(lambda x, a: x if a is None else x[i], models, axes, is_leaf=lambda x: x is None)


def device_mesh(devices=None):
    """A 1-D ``jax.sharding.Mesh`` named 'plants' over ``devices`` (default: all, every host)."""
    devices = jax.devices() if devices is None else devices
    return jax.sharding.Mesh(np.asarray(devices), ("plants",))


def plant_sharding(mesh):
    """The ``NamedSharding`` that splits a leading plant axis over ``mesh`` (None: None)."""
    return None if mesh is None else jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("plants"))


def _put(x, sharding):
    """A host array as a global jax.Array with ``sharding`` (works with several processes:
    every process holds the same full host array and supplies its own devices' shards)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _fetch(x):
    """A (global) result array as numpy on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _take(x, lo: int, hi: int, pad_to: int):
    """Rows lo..hi−1 of x (numpy), padded to ``pad_to`` rows by repeating the last one."""
    x = np.asarray(x)[lo:hi]
    if x.shape[0] < pad_to:
        x = np.concatenate([x, np.repeat(x[-1:], pad_to - x.shape[0], axis=0)])
    return x


class Mapped(NamedTuple):
    """What ``map_plants`` returns."""

    out: object  # fn's output for plants 0..done−1, numpy, leading axis done; None when no chunk finished
    done: int  # plants mapped: N, or fewer when a Ctrl-C stopped the map
    interrupted: bool  # a Ctrl-C under ``interrupt.watching()`` stopped it (``interruptible`` only)
    chunk: int  # plants per compiled call (a multiple of the device count)
    compile_s: float  # [s] wall time of the first chunk (tracing, compiling and running it)
    run_s: float  # [s] wall time of the later chunks


def map_plants(fn, models, axes, *batched, chunk: int, shared=(), mesh=None, interruptible: bool = False,
               progress=None) -> Mapped:
    """``fn`` over N plants, ``chunk`` plants per compiled call.

    fn(models_chunk, *shared, *batched_chunks) -> a pytree of arrays with a leading plant axis:
    a jitted ``jax.vmap`` of a one-plant function (``tuning.montecarlo.batch_metrics``, say).
    models: a batch of plants, leading N on the leaves where ``axes`` is 0 (``sample_models`` and
    ``batch_axes``; ``axes = 0`` batches every leaf: any pytree with a leading N, e.g. the
    shooting windows of identification); batched: more pytrees with a leading N (noise keys);
    shared: arguments passed whole to every call (gains, the reference). chunk is capped at N
    and rounded up to a multiple of the mesh's device count; the last chunk is padded by
    repeating its last plant, and the padding cut off.
    mesh: a 1-D ``Mesh`` ('plants', ``device_mesh``) to split each chunk over its devices (the
    shared arguments and the unbatched leaves replicated; several processes each supply their
    own devices' shards and receive the whole result), or None for the default device.
    interruptible: a Ctrl-C under ``tuning.interrupt.watching()`` stops the map after the
    finished chunks (``Mapped.interrupted``); otherwise it raises as usual.
    progress: optional callable(done, N, seconds) after each chunk."""
    N = n_plants((models, *batched), (axes, *(0,) * len(batched)))
    leaves, tree = jax.tree.flatten(models)
    ax = _leaf_axes(axes, models)
    nd = 1 if mesh is None else mesh.devices.size
    chunk = -(-min(chunk, -(-N // nd) * nd) // nd) * nd  # at most N, a multiple of the device count
    if mesh is not None:
        part, repl = plant_sharding(mesh), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        place = lambda x, a: _put(x, part if a == 0 else repl)  # noqa: E731
        shared = jax.tree.map(lambda x: _put(x, repl), shared)
    else:
        place = lambda x, a: x  # noqa: E731
    outs, t_first, t_rest, interrupted = [], 0.0, 0.0, False
    for lo in range(0, N, chunk):
        hi = min(lo + chunk, N)
        if interruptible and interrupt.requested():  # Ctrl-C under interrupt.watching(): keep the finished chunks
            interrupted = True
            break
        t0 = time.perf_counter()
        try:
            with interrupt.abortable() if interruptible else contextlib.nullcontext():
                mb = tree.unflatten([place(_take(x, lo, hi, chunk) if a == 0 else x, a) for x, a in zip(leaves, ax)])
                bb = [jax.tree.map(lambda x: place(_take(x, lo, hi, chunk), 0), b) for b in batched]
                out = jax.tree.map(lambda o: _fetch(o)[: hi - lo], fn(mb, *shared, *bb))
        except KeyboardInterrupt:
            if not interruptible:
                raise
            interrupted = True
            break
        outs.append(out)
        dt = time.perf_counter() - t0
        if lo == 0:
            t_first = dt
        else:
            t_rest += dt
        if progress is not None:
            progress(hi, N, dt)
    out = jax.tree.map(lambda *o: np.concatenate(o), *outs) if outs else None
    return Mapped(out=out, done=min(len(outs) * chunk, N), interrupted=interrupted, chunk=chunk,
                  compile_s=t_first, run_s=t_rest)

