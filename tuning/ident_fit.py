"""The least-squares machinery of identification (``tuning.identify``): the normal-equation
blocks of each shooting window by forward mode, their Schur complement over the start
corrections, Levenberg-Marquardt on the block normal equations and L-BFGS in Gauss-Newton
preconditioned coordinates (both the solvers of ``tuning.solvers``), and the compiled per-chunk programs (``CHUNK`` windows per call: the
programs do not depend on the number of windows)."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tuning.ident_model import Problem, Windows, window_residual
from tuning.plants import map_plants

CHUNK = 4  # windows per compiled call: the programs do not depend on the number of windows


@functools.partial(jax.jit, static_argnums=(0,))
def _res_chunk(static, model, phi, D, w, sq, sp):
    pb = Problem(model, *static)
    return jax.vmap(lambda d, w1: window_residual(pb, phi, d, w1=w1, sig_q=sq, sig_P=sp))(D, w)


@functools.partial(jax.jit, static_argnums=(0,))
def _blk_chunk(static, model, phi, D, w, sq, sp):
    """(``Blocks``, per-period scores (B, W, p)) of a chunk from one forward-mode Jacobian per window:
    the Levenberg-Marquardt iterations and the intervals share this one program (the scores cost a
    few percent of the Jacobian; a second program would cost its compilation and a second pass)."""
    return blocks_and_scores(Problem(model, *static), phi, D, w=w, sig_q=sq, sig_P=sp)


@functools.partial(jax.jit, static_argnums=(0,))
def _scores_chunk(static, model, phi, D, w, sq, sp):
    return time_scores(Problem(model, *static), phi, D, w=w, sig_q=sq, sig_P=sp)


@functools.partial(jax.jit, static_argnums=(0,))
def _grad_chunk(static, model, phi, D, w, sq, sp):
    """Per window of a chunk, by reverse mode (a few replays' cost, not the p + 4n tangents of the
    Jacobian): (g (B, p) J_θᵀr, h (B, k) J_δᵀr, rr (B,) rᵀr) at (phi, D)."""
    pb = Problem(model, *static)

    def one(d, w1):
        f = lambda ph, dd: 0.5 * jnp.sum(window_residual(pb, ph, dd, w1=w1, sig_q=sq, sig_P=sp) ** 2)  # noqa: E731
        c, (g, h) = jax.value_and_grad(f, argnums=(0, 1))(phi, d)
        return g, h, 2.0 * c

    return jax.vmap(one)(D, w)


def _chunked(fn, static, model, phi, D, w, sq, sp):
    """fn over the windows in chunks of CHUNK (``tuning.plants.map_plants``, every leaf of (D, w)
    batched: the last chunk padded and cut), results concatenated along the window axis."""
    return map_plants(lambda dw: fn(static, model, phi, *dw, sq, sp), (D, w), 0, chunk=CHUNK).out


class Blocks(NamedTuple):
    """Normal-equation blocks of the whitened least squares, per window w (leading axis B):
    A: (B, p, p) J_θᵀJ_θ; C: (B, p, k) J_θᵀJ_δ; E: (B, k, k) J_δᵀJ_δ; g: (B, p) J_θᵀr;
    h: (B, k) J_δᵀr; rr: (B,) rᵀr. (θ: the p log-factors; δ: the window's k start corrections.)"""

    A: jax.Array
    C: jax.Array
    E: jax.Array
    g: jax.Array
    h: jax.Array
    rr: jax.Array


# tangents per forward-mode pass of a window. Measured on a 2-core x86 CPU (6 joints, nonlinear
# plant, 500 periods, 73 tangents): 24 tangents at once cost 85 ms, 32 cost 139 ms, 40 cost 500 ms
# and all 73 cost 507 ms (the tangent state no longer fits the cache), and 4 windows at once cost
# more per window still; window by window in passes of at most LANES tangents the blocks of a
# window cost 0.29 s, against 1.16 s with the 73 tangents of 4 windows in one pass
LANES = 25


def _window_jacobians(pb: Problem, phi, d, w1, sig_q, sig_P):
    """(r, J_θ, J_δ) of one window at (phi, d): its weighted residuals and their Jacobians in the
    parameters θ (p columns) and the window's start corrections δ, by forward mode in passes of
    at most ``LANES`` tangents (``lax.map``, one after the other)."""
    p = phi.shape[0]
    f = lambda x: window_residual(pb, x[:p], x[p:], w1=w1, sig_q=sig_q, sig_P=sig_P)  # noqa: E731
    x = jnp.concatenate([phi, d])
    m = x.shape[0]
    ng = -(-m // LANES)
    G = -(-m // ng)  # passes of equal width
    V = jnp.eye(ng * G, m, dtype=x.dtype).reshape(ng, G, m)  # unit tangents, the rows past m zero
    JT = jax.lax.map(lambda Vg: jax.vmap(lambda v: jax.jvp(f, (x,), (v,))[1])(Vg), V).reshape(ng * G, -1)[:m]
    return f(x), JT[:p].T, JT[p:].T


def _each_window(one, D, w):
    """one(d, w1) over the windows of (D (B, k), w), one after the other (``lax.map``: a forward-mode
    pass over several windows at once is slower per window than one at a time, ``LANES``)."""
    return jax.lax.map(lambda a: one(*a), (D, w))


def blocks(pb: Problem, phi, D, *, w: Windows, sig_q, sig_P) -> Blocks:
    """``Blocks`` at (phi, D), by forward mode per window (p + 4n tangents: each window's
    corrections touch only its own residuals, so no dense Jacobian of all windows is formed)."""

    def one(d, w1):
        return _blocks_of(*_window_jacobians(pb, phi, d, w1, sig_q, sig_P))

    return _each_window(one, D, w)


def _blocks_of(r, Jt, Jd) -> Blocks:
    return Blocks(Jt.T @ Jt, Jt.T @ Jd, Jd.T @ Jd, Jt.T @ r, Jd.T @ r, r @ r)


def _period_scores(r, Jt, Jd, W: int, n: int):
    """(W, p) ``time_scores`` of one window from its residuals r and Jacobians J_θ, J_δ."""
    p = Jt.shape[1]
    E = Jd.T @ Jd
    lam, V = jnp.linalg.eigh(E)
    keep = lam > 1e-12 * jnp.maximum(lam.max(), 1e-300)
    Ei = (V * jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0)) @ V.T
    Jtil = Jt - Jd @ (Ei @ (Jd.T @ Jt))
    return (Jtil * r[:, None]).reshape(-1, W, n, p).sum((0, 2))  # rows: [channel, period, joint]


def blocks_and_scores(pb: Problem, phi, D, *, w: Windows, sig_q, sig_P):
    """(``blocks``, ``time_scores``) at (phi, D) from the same Jacobian of each window."""
    W, n = w.q.shape[-2], w.q.shape[-1]

    def one(d, w1):
        r, Jt, Jd = _window_jacobians(pb, phi, d, w1, sig_q, sig_P)
        return _blocks_of(r, Jt, Jd), _period_scores(r, Jt, Jd, W, n)

    return _each_window(one, D, w)


def time_scores(pb: Problem, phi, D, *, w: Windows, sig_q, sig_P):
    """(B, W, p) score of θ per window and period, the window's start corrections profiled out:
    s_t = Σ_rows of period t J̃ᵀr, J̃ = J_θ − J_δ (J_δᵀJ_δ)⁺ J_δᵀJ_θ (so Σ_t s_t is the window's
    ``ident_stats.window_scores`` entry). The input of the Newey-West covariance."""
    W, n = w.q.shape[-2], w.q.shape[-1]

    def one(d, w1):
        return _period_scores(*_window_jacobians(pb, phi, d, w1, sig_q, sig_P), W, n)

    return _each_window(one, D, w)


def _pinv_psd(M, rtol=1e-12):
    """Pseudo-inverse of symmetric PSD matrices (..., k, k) by eigen-decomposition."""
    lam, V = np.linalg.eigh(M)
    keep = lam > rtol * np.maximum(lam.max(-1, keepdims=True), 1e-300)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    return (V * inv[..., None, :]) @ np.swapaxes(V, -1, -2)


def reduced(bl: Blocks, mu: float = 0.0):
    """Schur complement of the start corrections (host, numpy): with damping mu (Levenberg-
    Marquardt, on the diagonals), returns S (p, p) = Σ A − C E⁻¹ Cᵀ, b (p,) = Σ g − C E⁻¹ h,
    and E⁻¹ (B, k, k). S⁻¹ is the θ block of the inverse information (corrections marginalised)."""
    A, C, E, g, h = (np.asarray(x) for x in (bl.A, bl.C, bl.E, bl.g, bl.h))
    if mu:
        A = A + mu * np.einsum("bii->bi", A)[..., None] * np.eye(A.shape[-1])
        E = E + mu * np.einsum("bii->bi", E)[..., None] * np.eye(E.shape[-1])
    Ei = _pinv_psd(E)
    CEi = C @ Ei
    S = A.sum(0) - np.einsum("bpk,bqk->pq", CEi, C)
    b = g.sum(0) - np.einsum("bpk,bk->p", CEi, h)
    return S, b, Ei


def lm_step(bl: Blocks, mu: float, phi=None, *, prior_w: float = 0.0):
    """Levenberg-Marquardt step (Δθ (p,), ΔD (B, k)) for damping mu, with the prior term
    ½ prior_w |phi|² (a weak pull of the log-factors toward the nominal values) when given."""
    S, b, Ei = reduced(bl, mu)
    if prior_w:
        S = S + prior_w * (1 + mu) * np.eye(S.shape[0])
        b = b + prior_w * np.asarray(phi)
    dth = -np.linalg.lstsq(S, b, rcond=1e-13)[0]
    C, h = np.asarray(bl.C), np.asarray(bl.h)
    dD = -np.einsum("bkl,bl->bk", Ei, h + np.einsum("bpk,p->bk", C, dth))
    return dth, dD



def lbfgs_fit(compiled, z0, iterations: int, *, max_step: float = math.inf, progress=False):
    """Minimise a cost by the project's one L-BFGS (``tuning.solvers.lbfgs``: two-loop direction,
    Armijo backtracking, non-finite trials rejected) under its one driver
    (``tuning.solvers.minimise``) from the flat point z0 (d,); ``compiled``: (vg, traces) with
    ``vg(z) -> ((cost, {"diverged": bool}), gradient (d,))`` compiled once
    (``tuning.grad.value_and_grad``). No trust region by default (``max_step`` ∞): in the
    Gauss-Newton preconditioned coordinates of identify the cost is nearly ½|z − z*|² and the
    optimum lies √(2·cost) units away, thousands at the start, where a cap of one unit per step
    leaves the fit far from it (measured in the identification notes). Stops (``tuning.solvers.Stopped``)
    when the gradient's ∞-norm is below 1e-9 (GTOL), the cost fell by at most 1e-10 of itself over
    3 iterations (FTOL), no trial decreased it (NO_DESCENT), or at ``iterations`` (ITERATIONS).
    progress: the driver's (False: silent). Returns (z, costs after each iteration, the start's
    first, stopped)."""
    from tuning.solvers import OptConfig, minimise

    cfg = OptConfig(iterations=iterations, max_step=max_step, ftol=1e-10, gtol=1e-9, patience=3)
    sol = minimise(None, z0, cfg=cfg, compiled=compiled, progress=progress)
    return sol.theta, sol.history["loss"], sol.stopped


def _with_diagonal(cov, var):
    """cov (p, p) rescaled so that its diagonal is var (p,), the correlations kept."""
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    f = np.sqrt(np.maximum(var, 0.0)) / d
    return cov * np.outer(f, f)


def _levenberg_marquardt(res_jit, blk_jit, clamp, phi, D, sq, sp, iterations: int, prior_w: float = 0.0,
                         progress=None, tau_of=None, grad_jit=None, chord: int = 0):
    """Levenberg-Marquardt on ½ rᵀr + ½ prior_w |phi|² over (θ, D) with the block normal
    equations, run by the one driver (``tuning.solvers.minimise`` with an ``LMConfig``: the
    damping of ``tuning.solvers.lm``) on this least-squares problem: the point (phi, D), its
    linearisation the window blocks, its step ``lm_step``; θ = clamp(phi) (the step is taken in
    phi, where the clamp's slope is ≈ 1). progress(line) after each iteration. tau_of(r) -> the
    correlation time [samples] of the whitened residuals r (B, W·n·c) at the point (None: 1,
    white); it and the residual variance scale the convergence tests (``threshold`` below).
    grad_jit(θ, D, sq, sp) -> (g (B, p), h (B, k), rr): the gradients per window
    (``_grad_chunk``), for up to ``chord`` chord steps after each accepted step (0: plain
    Levenberg-Marquardt). Returns (phi, D, costs after each Jacobian iteration,
    ``tuning.solvers.Stopped``): GTOL the Gauss-Newton step predicts a decrease below the
    threshold (converged), FTOL three iterations in a row lowered the cost by less than it
    (stalled), NO_DESCENT no damped step lowered the cost (or by less than the arithmetic
    resolves), ITERATIONS the cap."""
    from tuning.solvers import LMConfig, minimise
    from tuning.solvers.lm import Problem

    seen = []  # (point, its residuals) of the last costs evaluated: the residuals of a state's point

    def residuals(x):
        ph, DD = x
        r = np.asarray(res_jit(clamp(ph), DD, sq, sp))
        seen[:] = (seen + [(x, r)])[-2:]
        return r

    def cost(x):
        r = residuals(x)
        return 0.5 * (sum_squares(r) + prior_w * float(np.sum(np.asarray(x[0]) ** 2)))

    def threshold(x):
        # converged: the full Gauss-Newton step would lower the cost by less than 1e-3 of its
        # statistical scale. With white residuals at their own σ the cost is ½χ², and a decrease of
        # 1e-3 moves the estimates by far less than their standard deviations (Δχ² = 1 is one σ);
        # on the scale of the intervals the cost is s² times that χ² (σ estimated; s² ≫ 1 in a first
        # fit at the sensor noise with model error) and the data hold about τ times less
        # information than χ² counts (residuals correlated over τ samples; the robust variances are
        # up to τ times the Gauss-Newton ones): a predicted decrease below 1e-3·s²·τ. The decrease
        # predicted, not the one achieved: a step shortened by a large damping lowers the cost
        # little where the fit is still far from its optimum. Stalled: three iterations in a row
        # lowered the cost by less than it (the replay is not smooth: dead zone, valve play,
        # stiction; its Gauss-Newton model can predict a decrease that no step achieves)
        r = next((r for y, r in seen if y is x), None)
        r = residuals(x) if r is None else r
        tau = 1.0 if tau_of is None else max(float(tau_of(r)), 1.0)
        return 1e-3 * tau * float(np.mean(r**2))

    def refine(st, bl, drop):
        # chord steps: the gradient exact at the new point (reverse mode, a few replays' cost), the
        # curvature of the blocks just formed, at the damping of the step accepted; kept while they
        # lower the cost by at least a quarter of the step before (a window's Jacobian pass costs
        # 0.29 s, its gradient 0.08 s)
        for _ in range(chord if grad_jit is not None else 0):
            ph, DD = st.x
            g, h, _ = grad_jit(clamp(ph), DD, sq, sp)
            dth, dD = lm_step(bl._replace(g=np.asarray(g), h=np.asarray(h)), st.mu * 10.0, ph, prior_w=prior_w)
            x2 = (ph + jnp.asarray(dth, ph.dtype), DD + jnp.asarray(dD, DD.dtype))
            c2 = cost(x2)
            if not (np.isfinite(c2) and c2 < st.cost):
                break
            d2, st = st.cost - c2, st._replace(x=x2, cost=c2)
            if d2 < 0.25 * drop:
                break
            drop = d2
        return st

    pb = Problem(cost=cost, linearise=lambda x: blk_jit(clamp(x[0]), x[1], sq, sp),
                 solve=lambda bl, mu, x: lm_step(bl, mu, x[0], prior_w=prior_w), threshold=threshold, predicted=lambda bl, x: predicted_decrease(bl, x[0], prior_w),
                 refine=refine)
    sol = minimise(None, (phi, D), cfg=LMConfig(iterations=iterations), problem=pb, progress=progress or False)
    phi, D = sol.theta
    return phi, D, sol.history["loss"], sol.stopped


def sum_squares(r) -> float:
    """Σ r² of an array, inf where it overflows (a replay that diverges at a trial point: the step
    is rejected, no warning printed)."""
    with np.errstate(over="ignore", invalid="ignore"):
        v = float(np.sum(np.square(r)))
    return v if np.isfinite(v) else math.inf


def predicted_decrease(bl: Blocks, phi, prior_w: float = 0.0) -> float:
    """The decrease of ½ rᵀr + ½ prior_w |phi|² that the undamped Gauss-Newton step from the point
    of ``bl`` predicts: −½ (gradient · step) over θ and every window's start corrections."""
    dth, dD = lm_step(bl, 0.0, phi, prior_w=prior_w)
    g = np.asarray(bl.g).sum(0) + prior_w * np.asarray(phi)
    return float(-0.5 * (g @ dth + np.sum(np.asarray(bl.h) * dD)))


def _inv_sqrt(M):
    """M^(-1/2) of symmetric PSD (..., k, k); directions without information left unit."""
    lam, V = np.linalg.eigh(np.asarray(M))
    keep = lam > 1e-12 * np.maximum(lam.max(-1, keepdims=True), 1e-300)
    f = np.where(keep, 1.0 / np.sqrt(np.where(keep, lam, 1.0)), 1.0)
    return (V * f[..., None, :]) @ np.swapaxes(V, -1, -2)


def _apply_precond(P, z, p, B, k):
    Pth, Pd = P
    return jnp.concatenate([Pth @ z[:p], jnp.einsum("bkl,bl->bk", Pd, z[p:].reshape(B, k)).reshape(-1)])


def _precond_cost(pb, w, clamp, p, B, k, x0, P, z, sq, sp):
    x = x0 + _apply_precond(P, z, p, B, k)
    phi, D = x[:p], x[p:].reshape(B, k)
    r = jax.vmap(lambda d, w1: window_residual(pb, clamp(phi), d, w1=w1, sig_q=sq, sig_P=sp))(D, w)
    return 0.5 * jnp.sum(r**2)

