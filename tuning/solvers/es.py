"""Gradient-free baselines over the flat unconstrained gain parameters x (d = 3n numbers), as
optax-style pairs ``init(x, f, cfg=...) -> state`` / ``update(state, f_batch, cfg=...) -> state``,
driven by ``tuning.solvers.minimise`` with an ``EsConfig``.

Both evaluate populations with one ``jax.vmap``-ed, jit-compiled forward loss (``batched``: a
batch of closed-loop rollouts per call), λ rollouts per generation.

- random search (``random_init``/``random_update``): (1+λ) search — λ Gaussian samples around
  the best point so far, step σ shrunk by ``shrink`` when a generation brings no improvement.
- ES (``es_init``/``es_update``): a (μ/μ_w, λ) evolution strategy with cumulative step-size
  adaptation (CSA), the isotropic core of CMA-ES (Hansen, "The CMA Evolution Strategy: A
  Tutorial", 2016, eqs. 43–44), without covariance learning ("CMA-ES-lite"); the best sample so
  far is tracked (the mean itself is not evaluated).

The states hold a ``numpy.random.Generator`` (seeded by ``cfg.seed``), which each update
advances in place: a state is used once, as optax's are.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def batched(loss_fn: Callable):
    """loss_fn(x: (d,)) -> () loss  ⟶  jit(vmap) over (λ, d) -> (λ,); non-finite losses become +inf."""
    def f(X):
        l = jax.vmap(loss_fn)(X)
        return jnp.where(jnp.isfinite(l), l, jnp.inf)

    return jax.jit(f)


class RandomState(NamedTuple):
    x: np.ndarray  # (d,) best point so far
    f: float  # its loss
    sigma: float  # sampling step in x
    rng: np.random.Generator


def random_init(x, f, *, cfg, rng=None) -> RandomState:
    """The search at x (d,) of loss f; rng: the generator (default: seeded by cfg.seed)."""
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    return RandomState(x=np.asarray(x, float), f=float(f), sigma=cfg.sigma, rng=rng)


def random_update(st: RandomState, f_batch: Callable, *, cfg) -> RandomState:
    """One generation of λ = cfg.lam samples (``f_batch``: (λ, d) -> (λ,) losses)."""
    X = st.x + st.sigma * st.rng.standard_normal((cfg.lam, st.x.size))
    L = np.asarray(f_batch(jnp.asarray(X)))
    i = int(np.argmin(L))
    if L[i] < st.f:
        return st._replace(x=X[i], f=float(L[i]))
    return st._replace(sigma=st.sigma * cfg.shrink)


class EsState(NamedTuple):
    m: np.ndarray  # (d,) the mean
    sigma: float  # step size
    p_s: np.ndarray  # (d,) the evolution path of σ
    x: np.ndarray  # (d,) best sample so far (the start point first)
    f: float  # its loss
    rng: np.random.Generator


def _weights(d: int, lam: int):
    """(w (μ,), μ_eff, c_σ, d_σ, E‖N(0, I_d)‖) of the (μ/μ_w, λ)-ES with CSA."""
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mu_eff = 1.0 / np.sum(w**2)
    c_s = (mu_eff + 2) / (d + mu_eff + 5)
    d_s = 1 + 2 * max(0.0, np.sqrt((mu_eff - 1) / (d + 1)) - 1) + c_s
    chi = np.sqrt(d) * (1 - 1 / (4 * d) + 1 / (21 * d * d))
    return w, mu_eff, c_s, d_s, chi


def es_init(x, f, *, cfg, rng=None) -> EsState:
    """The strategy with its mean at x (d,) of loss f."""
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    m = np.asarray(x, float)
    return EsState(m=m, sigma=cfg.sigma, p_s=np.zeros(m.size), x=m.copy(), f=float(f), rng=rng)


def es_update(st: EsState, f_batch: Callable, *, cfg) -> EsState:
    """One generation: λ samples, the weighted mean of the best μ = λ//2, the CSA step size."""
    d = st.m.size
    w, mu_eff, c_s, d_s, chi = _weights(d, cfg.lam)
    Z = st.rng.standard_normal((cfg.lam, d))
    X = st.m + st.sigma * Z
    L = np.asarray(f_batch(jnp.asarray(X)))
    order = np.argsort(L)
    x, f = st.x, st.f
    if L[order[0]] < f:
        f, x = float(L[order[0]]), X[order[0]].copy()
    z_w = w @ Z[order[: w.size]]
    p_s = (1 - c_s) * st.p_s + np.sqrt(c_s * (2 - c_s) * mu_eff) * z_w
    sigma = st.sigma * np.exp((c_s / d_s) * (np.linalg.norm(p_s) / chi - 1))
    return EsState(m=st.m + st.sigma * z_w, sigma=sigma, p_s=p_s, x=x, f=f, rng=st.rng)


SEARCHES = {"es": (es_init, es_update), "random": (random_init, random_update)}

__all__ = ["batched", "RandomState", "random_init", "random_update", "EsState", "es_init", "es_update", "SEARCHES"]
