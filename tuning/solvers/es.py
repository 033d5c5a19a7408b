"""Gradient-free baselines over the unconstrained gain parameters θ (3n numbers).

Both evaluate populations of θ with one ``jax.vmap``-ed, jit-compiled forward loss (a batch of
closed-loop rollouts per call) and count every rollout.

- ``random_search``: (1+λ) search — λ Gaussian samples around the best point so far, step σ
  shrunk by ``shrink`` when a generation brings no improvement.
- ``es``: a (μ/μ_w, λ) evolution strategy with cumulative step-size adaptation (CSA), the
  isotropic core of CMA-ES (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016, eqs. 43–44),
  without covariance learning ("CMA-ES-lite").
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class SearchResult(NamedTuple):
    x: np.ndarray  # (d,) best θ (flattened)
    loss: float  # its loss
    history: dict  # per generation: rollouts (cumulative), best loss, seconds (cumulative)


def batched(loss_fn: Callable):
    """loss_fn(x: (d,)) -> () loss  ⟶  jit(vmap) over (λ, d); non-finite losses become +inf."""
    def f(X):
        l = jax.vmap(loss_fn)(X)
        return jnp.where(jnp.isfinite(l), l, jnp.inf)

    return jax.jit(f)


def random_search(f_batch, x0, budget: int, lam: int = 8, sigma: float = 0.3, shrink: float = 0.7,
                  seed: int = 0, target: float = -np.inf) -> SearchResult:
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, float)
    best = float(f_batch(x[None])[0])
    n, t0 = 1, time.perf_counter()
    hist = {"rollouts": [n], "best": [best], "seconds": [0.0]}
    while n + lam <= budget and best > target:
        X = x + sigma * rng.standard_normal((lam, x.size))
        L = np.asarray(f_batch(jnp.asarray(X)))
        n += lam
        i = int(np.argmin(L))
        if L[i] < best:
            best, x = float(L[i]), X[i]
        else:
            sigma *= shrink
        hist["rollouts"].append(n)
        hist["best"].append(best)
        hist["seconds"].append(time.perf_counter() - t0)
    return SearchResult(x=x, loss=best, history=hist)


def es(f_batch, x0, budget: int, lam: int = 8, sigma: float = 0.3, seed: int = 0,
       target: float = -np.inf) -> SearchResult:
    """(μ/μ_w, λ)-ES with CSA; the mean is evaluated each generation (counted) to track the best."""
    rng = np.random.default_rng(seed)
    d = np.asarray(x0).size
    m = np.asarray(x0, float)
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mu_eff = 1.0 / np.sum(w**2)
    c_s = (mu_eff + 2) / (d + mu_eff + 5)
    d_s = 1 + 2 * max(0.0, np.sqrt((mu_eff - 1) / (d + 1)) - 1) + c_s
    chi = np.sqrt(d) * (1 - 1 / (4 * d) + 1 / (21 * d * d))  # E‖N(0, I)‖
    p_s = np.zeros(d)
    best_x, best = m.copy(), float(f_batch(m[None])[0])
    n, t0 = 1, time.perf_counter()
    hist = {"rollouts": [n], "best": [best], "seconds": [0.0]}
    while n + lam <= budget and best > target:
        Z = rng.standard_normal((lam, d))
        X = m + sigma * Z
        L = np.asarray(f_batch(jnp.asarray(X)))
        n += lam
        order = np.argsort(L)
        if L[order[0]] < best:
            best, best_x = float(L[order[0]]), X[order[0]].copy()
        z_w = w @ Z[order[:mu]]
        m = m + sigma * z_w
        p_s = (1 - c_s) * p_s + np.sqrt(c_s * (2 - c_s) * mu_eff) * z_w
        sigma *= np.exp((c_s / d_s) * (np.linalg.norm(p_s) / chi - 1))
        hist["rollouts"].append(n)
        hist["best"].append(best)
        hist["seconds"].append(time.perf_counter() - t0)
    return SearchResult(x=best_x, loss=best, history=hist)


__all__ = ["SearchResult", "batched", "random_search", "es"]
