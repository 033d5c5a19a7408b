"""Sticking joint friction as an implicit (set-valued) Coulomb/Stribeck impulse in the velocity step
(``PlantOptions.friction_model = 'stick'``; Kikuuwe et al., "Proxy-based sliding mode control" /
implicit Coulomb friction, IEEE T-RO 2005; Stewart & Trinkle's time stepping, IJNME 1996).

Per plant step of length dt, after the velocity without friction v* = v + dt M⁻¹(τ − h):

    v⁺ = v* − dt W F,   W = M(q)⁻¹,   F_j ∈ F_lim,j · Sgn(v⁺_j)   (Sgn(0) = [−1, 1])

per joint j: a joint that friction can stop within the step stops exactly (v⁺_j = 0, |F_j| ≤
F_lim,j); one that it cannot slides with F_j = ±F_lim,j against its new velocity. F_lim is the
Stribeck level at the step's start speed, ``nonlinearities.stribeck_level`` (F_s at rest, F_c
when sliding fast): a joint at rest holds any torque up to F_s, and its position does not move.

F is the minimiser of ½ dt FᵀWF − Fᵀv* over the box |F_j| ≤ F_lim,j (maximum dissipation: v⁺ is
the minimiser of ½‖v⁺ − v*‖²_M + dt Σ F_lim,j |v⁺_j|), a box QP with W symmetric positive
definite, so the solution is unique. It is solved by ``NEWTON`` active-set (semismooth Newton)
steps from F = 0: per joint j, y_j = F_j + v⁺_j / (dt W_jj) is the force that would stop it with
the others' forces held (1/W_jj is its effective inertia, the one felt with the other joints
free; the first step is each joint alone); the joints with |y_j| ≤ F_lim,j stick (v⁺_j = 0, a
linear equation in F), the others slide at ±F_lim,j: one n×n solve per step. Its result is the
exact solution when it meets every condition (sticking joints within their limits, sliding
joints' forces against their velocities); on the paper's circle with every nonlinearity on it did
in all 20 000 steps from the third step on. Where it does not (several coupled joints changing
state at once), ``SWEEPS`` sweeps of projected Gauss-Seidel from F = 0 (joint by joint,
F_j ← clip(y_j, ±F_lim,j)) give a new start for the active-set steps, whose result is kept when
exact, else the Gauss-Seidel one (on random strongly coupled 6-joint problems: exact in 99 %).
Each Gauss-Seidel update lowers the kinetic energy ½ v⁺ᵀMv⁺ (by (2t − t²)·½ v⁺_j²/W_jj, t ∈ [0, 1]
the clipped fraction of the full update), so even that result never has more kinetic energy
than v*; the exact one never has either (ΔKE = −dt Σ F_lim,j |v⁺_j| − ½ dt² FᵀWF ≤ 0).

The step is piecewise smooth in its inputs (clips and linear solves) and continuous wherever the
active-set result is taken: gradients are finite everywhere and exact almost everywhere; a joint
at rest has zero velocity derivative, and how far a joint breaks away is continuous in what
pushed it. Cost per step, only with friction on: one CRBA, one Gauss-Jordan inversion of M, the
``NEWTON`` n×n solves, and the fallback's sweeps where it is taken.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax import nonlinearities
from hydrojax.dynamics import mass_matrix
from hydrojax.types import Array, Model

NEWTON = 4  # active-set steps
SWEEPS = 3  # projected Gauss-Seidel sweeps of the fallback


def _gauss_jordan(A, B):
    """A⁻¹B for A (n, n) whose leading principal minors are all positive (no pivoting needed: an
    SPD matrix, or the active-set matrix of ``_newton``), B (n,) or (n, m). Unrolled over the
    static n: a few fused row operations instead of a LAPACK call (faster at the arm's n)."""
    for k in range(A.shape[0]):
        r, bk = A[k] / A[k, k], B[k] / A[k, k]
        c = A[:, k].at[k].set(0.0)
        A = (A - c[:, None] * r[None, :]).at[k].set(r)
        B = (B - (c[:, None] * bk[None] if B.ndim == 2 else c * bk)).at[k].set(bk)
    return B


def _pgs(W, v_star, limit, dt, sweeps):
    """Projected Gauss-Seidel on the box QP from F = 0 (the fallback). Returns (F, v⁺)."""
    n = v_star.shape[0]
    d = jnp.diagonal(W)
    F, v = jnp.zeros_like(v_star), v_star
    for _ in range(sweeps):  # static: a few copies of the joint update (no inner loop in the program)
        for j in range(n):
            Fj = jnp.clip(F[j] + v[j] / (dt * d[j]), -limit[j], limit[j])
            v = v - dt * W[:, j] * (Fj - F[j])
            F = F.at[j].set(Fj)
    return F, v


def _newton(W, v_star, limit, dt, F, v):
    """One active-set step from (F, v⁺): returns (F, v⁺, stick (n,) bool)."""
    d = jnp.diagonal(W)
    y = F + v / (dt * d)  # per joint: the force that would stop it, the others' forces held
    stick = jnp.abs(y) <= limit
    # rows of sticking joints: v⁺_j = 0 scaled by 1/(dt W_jj), i.e. (W_j: / W_jj) F = v*_j/(dt W_jj)
    # (unit diagonal); rows of sliding joints: F_j = ±F_lim,j. Nonsingular: det = det W_SS / Π W_jj.
    A = jnp.where(stick[:, None], W / d[:, None], jnp.eye(W.shape[0], dtype=W.dtype))
    b = jnp.where(stick, v_star / (dt * d), limit * jnp.sign(y))
    F = _gauss_jordan(A, b)
    return F, v_star - dt * W @ F, stick


def solve(W: Array, v_star: Array, limit: Array, *, dt, newton: int = NEWTON, sweeps: int = SWEEPS):
    """The friction impulse of one step (module doc).

    Args:
        W: (n, n) inverse joint-space inertia M(q)⁻¹ (symmetric positive definite).
        v_star: (n,) [rad/s or m/s] velocity after the step without friction.
        limit: (n,) [N m or N] friction limits F_lim ≥ 0.
        dt: [s] step length.
        newton, sweeps: static; active-set steps, and sweeps of the fallback.

    Returns:
        v: (n,) velocity after the step, exactly 0 on the joints that stick;
        F: (n,) [N m or N] the friction forces (|F_j| ≤ F_lim,j; they oppose v⁺);
        exact: () bool, whether the active-set result solved the problem (else: the fallback's).
    """
    F, v, exact = _active_set(W, v_star, limit, dt, jnp.zeros_like(v_star), v_star, newton)
    # only where that failed (under vmap both branches run, as with a select): projected
    # Gauss-Seidel, then the active-set steps again from its result, kept when exact
    return jax.lax.cond(exact, lambda: (v, F, exact), lambda: _fallback(W, v_star, limit, dt, newton, sweeps))


def _active_set(W, v_star, limit, dt, F, v, steps):
    """``steps`` active-set steps from (F, v⁺); returns (F, v⁺, exact ()), sticking joints' v⁺ = 0."""
    for _ in range(steps):
        F, v, stick = _newton(W, v_star, limit, dt, F, v)
    tol = 64 * jnp.finfo(W.dtype).eps
    exact = jnp.all(jnp.where(stick, jnp.abs(F) <= limit * (1 + tol), F * v >= 0))
    return jnp.clip(F, -limit, limit), jnp.where(stick, 0.0, v), exact


def _fallback(W, v_star, limit, dt, newton, sweeps):
    F0, v0 = _pgs(W, v_star, limit, dt, sweeps)
    F, v, exact = _active_set(W, v_star, limit, dt, F0, v0, max(newton // 2, 1))
    return jnp.where(exact, v, v0), jnp.where(exact, F, F0), exact


def inverse_inertia(model: Model, q: Array) -> Array:
    """(n, n) M(q)⁻¹ (armature included) of the CRBA matrix, symmetrised (Gauss-Jordan: M is SPD)."""
    M = mass_matrix(model, q)
    W = _gauss_jordan(M, jnp.eye(M.shape[0], dtype=M.dtype))
    return 0.5 * (W + W.T)


def step(model: Model, q: Array, v: Array, v_star: Array, dt) -> Array:
    """(n,) velocity after one step with sticking friction: ``solve`` with W = M(q)⁻¹ and the
    Stribeck level at the step's start speed v (n,) as limits; v_star (n,) as ``solve``."""
    W = inverse_inertia(model, q)
    return solve(W, v_star, nonlinearities.stribeck_level(model.nl, v), dt=dt)[0]
