"""The loop at the valve inputs and its frequency response.

The loop is the one ``hydrojax.analysis.stability`` linearises: one control period at an operating point,
with the valve currents as the inputs (``stability._blocks``). Cut at all the valve inputs
(the current the plant receives, w, no longer the current the controller computes, y = u_k):

    x(k+1) = A x(k) + B w(k),   y(k) = C x(k),   x = (plant q, v, P_L, x_v; controller memory)

    A = [[Jpx, 0], [Jmem]],  B = [[Jpu], [0]],  C = Ju

(the controller keeps its own u(k−1): it is the velocity form's integrator, part of the loop). The
loop closes with w = y, so the frequency response G(z) = C (zI − A)⁻¹ B (n, n) at z = e^{iωL}
enters positively; in the negative-feedback convention of the textbooks the loop transfer at the
inputs is L_i = −G (the closed loop's poles are the z with det(I + L_i(z)) = 0) and the input
sensitivity S = (I + L_i)⁻¹.

Loop-at-a-time (``loop_at_a_time``): the loop broken at joint j's valve current, the others
closed, is the scalar L_j = 1/S_jj − 1 (the Schur complement of the other loops; Skogestad &
Postlethwaite, "Multivariable feedback control", 2nd ed., sec. 9.1); its margins are read in
``hydrojax.analysis.margins``.

Disk margin: the symmetric (σ = 0) disk margin at the valve inputs (Seiler, Packard & Gahinet
2020, "An introduction to disk margins", IEEE Control Systems 40(5)): the loop stays stable for
every simultaneous, independent perturbation of the n input channels by factors
f_j = (1 + δ_j/2)/(1 − δ_j/2), |δ_j| < α, with α = 1 / max_ω μ(S − I/2) (μ for a diagonal complex
Δ). μ is bounded above by σ̄(D (S − I/2) D⁻¹) for every positive diagonal D (D from Osborne's
balancing, ``stability._balance``, or the identity, whichever is lower: ``mu_upper_bound``), so
the α reported is a guaranteed lower bound of the margin (at the frequencies evaluated). The
loop-at-a-time disk margin of joint j is α_j = 1/max_ω |S_jj − 1/2|, and α ≤ α_j (``disk_peaks``).
A disk margin α is the gain interval [(2−α)/(2+α), (2+α)/(2−α)] with the phase ±2 atan(α/2)
(``disk_gain_db``, ``disk_phase_deg``).

Frequencies are in Hz on a log grid from ``F_MIN`` to the Nyquist frequency 1/(2L)
(``frequency_grid``). Float64 is recommended (the loop's states span rad, Pa, m and mA; the
state-space is balanced once before any solve).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.analysis import stability
from hydrojax.controllers import Gains
from hydrojax.rollout import RolloutConfig
from hydrojax.types import Model


F_MIN = 0.01  # [Hz] lowest frequency of the default grid


PER_DECADE = 160  # grid points per decade of the default grid (a step of x1.0145: a hydraulic


class InputLoop(NamedTuple):
    """The loop at the valve inputs, cut open (module doc), in balanced coordinates (a batch adds a
    leading axis P to every field)."""

    A: jax.Array  # (m, m) one-period map with the valve inputs held open
    B: jax.Array  # (m, n) [state / mA] valve current applied → next state
    C: jax.Array  # (n, m) [mA / state] state → controller output u_k


def from_blocks(Jc, Jp, n: int, *, balance: bool = True) -> InputLoop:
    """``InputLoop`` from ``stability._blocks``' Jc (n + m_c, m) and Jp (m_p, m_p + n), balanced
    (a diagonal similarity, Osborne's, which leaves the transfer function unchanged) unless
    ``balance`` is False (then in the states of ``stability.period_map``)."""
    mp = Jp.shape[0]
    m = Jc.shape[1]
    Jpx, Jpu = Jp[:, :mp], Jp[:, mp:]
    Ju, Jmem = Jc[:n], Jc[n:]
    A = jnp.concatenate([jnp.concatenate([Jpx, jnp.zeros((mp, m - mp), Jp.dtype)], axis=1), Jmem], axis=0)
    B = jnp.concatenate([Jpu, jnp.zeros((m - mp, n), Jp.dtype)], axis=0)
    loop = InputLoop(A, B, Ju)
    return balanced(loop) if balance else loop


def balanced(loop: InputLoop) -> InputLoop:
    """``loop`` in the coordinates D⁻¹ x with D from Osborne's balancing of |A| (no gradient flows
    through D: the transfer function does not depend on it)."""
    d = jax.lax.stop_gradient(stability._balance(loop.A))
    return InputLoop(loop.A * d[None, :] / d[:, None], loop.B / d[:, None], loop.C * d[None, :])


def input_loop(model: Model, gains: Gains, cfg: RolloutConfig, *, op: stability.OperatingPoint) -> InputLoop:
    """The ``InputLoop`` at one operating point (the plant of ``stability.analysis_config(cfg)``)."""
    Jc, Jp = stability._blocks(model, gains, cfg, op)
    return from_blocks(Jc, Jp, op.q_d.shape[-1])


def input_loops(model, gains, cfg, ops) -> InputLoop:
    """``InputLoop`` batch (leading axis P) at every operating point of the batch ``ops``."""
    return jax.vmap(lambda op: input_loop(model, gains, cfg, op=op))(ops)


def closed_loop(loop: InputLoop):
    """(m, m) the closed loop's one-period map A + B C (w = y)."""
    return loop.A + loop.B @ loop.C


def frequency_grid(L: float, per_decade: int = PER_DECADE, f_min: float = F_MIN) -> np.ndarray:
    """(F,) [Hz] log-spaced frequencies from f_min to the Nyquist frequency 1/(2L), both included."""
    if not L > 0:
        raise ValueError(f"L (sampling time) must be > 0 s, got {L}")
    f_max = 0.5 / L
    if not 0 < f_min < f_max:
        raise ValueError(f"f_min must be in (0, {f_max:g}) Hz (the Nyquist frequency), got {f_min}")
    if per_decade < 2:
        raise ValueError(f"per_decade must be >= 2, got {per_decade}")
    F = int(np.ceil(np.log10(f_max / f_min) * per_decade)) + 1
    return np.geomspace(f_min, f_max, F)


def _cdtype(dtype):
    return jnp.result_type(dtype, jnp.complex64)


def _map(fn, x, core: int):
    """fn applied to x (…, *core dims) over all its leading axes one item at a time (``lax.map``),
    never batched: the CPU's LAPACK kernels (LU, SVD, eigenvalues) split a batch over the intra-op
    thread pool and wait for it, and two such batched calls running side by side can each hold a
    pool thread the other waits for (seen as a hang on 2 cores); one matrix per call runs inline.
    So nothing here is vmapped over matrices that go to LAPACK (and a caller should map over
    plants or points with ``lax.map`` too)."""
    lead = x.shape[: x.ndim - core]
    flat = x.reshape((-1,) + x.shape[x.ndim - core:])
    out = jax.lax.map(fn, flat)
    return jax.tree.map(lambda o: o.reshape(lead + o.shape[1:]), out)


def frequency_response(loop: InputLoop, f_hz, L):
    """(F, n, n) complex G(z) = C (zI − A)⁻¹ B at z = e^{i 2π f L} for f_hz (F,) [Hz] (the loop
    closes with w = y: L_i = −G in the negative-feedback convention)."""
    cd = _cdtype(loop.A.dtype)
    z = jnp.exp(1j * 2.0 * jnp.pi * jnp.asarray(f_hz, loop.A.dtype) * L).astype(cd)
    eye = jnp.eye(loop.A.shape[-1], dtype=cd)
    B = loop.B.astype(cd)
    A, C = loop.A.astype(cd), loop.C.astype(cd)
    return _map(lambda zz: C @ jnp.linalg.solve(zz * eye - A, B), z, 0)


def sensitivity(G):
    """(…, n, n) input sensitivity S = (I + L_i)⁻¹ = (I − G)⁻¹ of a response G (…, n, n)."""
    eye = jnp.eye(G.shape[-1], dtype=G.dtype)
    return _map(lambda g: jnp.linalg.inv(eye - g), G, 2)


def loop_at_a_time(G):
    """(…, n) complex L_j: the loop broken at input j, the others closed, in the negative-feedback
    convention (the closed loop's poles are the zeros of 1 + L_j): L_j = 1/S_jj − 1."""
    S = sensitivity(G)
    return 1.0 / jnp.diagonal(S, axis1=-2, axis2=-1) - 1.0


def _sigma_max(M):
    """(…,) largest singular value of M (…, n, n)."""
    return _map(lambda m: jnp.linalg.svd(m, compute_uv=False)[0], M, 2)


def mu_upper_bound(M):
    """(…,) an upper bound of μ(M) for a diagonal complex Δ, M (…, n, n): the smaller of σ̄(M)
    and σ̄(D M D⁻¹) with D from Osborne's balancing of |M| (any positive diagonal D gives a bound)."""
    def one(Mf):
        nz = Mf != 0  # |0| has no derivative: zero entries stay out of the balancing's sums
        d = stability._balance(jnp.where(nz, jnp.abs(jnp.where(nz, Mf, 1.0)), 0.0))
        return jnp.minimum(_sigma_max(Mf), _sigma_max(Mf * d[None, :] / d[:, None]))

    return _map(one, M, 2)


def disk_peaks(G):
    """((…,) μ upper bound of S − I/2, (…, n) |S_jj − 1/2|) of a response G (…, n, n): the
    symmetric disk margins are 1 / their maxima over frequency."""
    S = sensitivity(G)
    eye = jnp.eye(G.shape[-1], dtype=G.dtype)
    M = S - 0.5 * eye
    return mu_upper_bound(M), jnp.abs(jnp.diagonal(M, axis1=-2, axis2=-1))


def disk_gain_db(alpha):
    """[dB] (low, high) of the gain interval of a symmetric disk margin α: 20 log₁₀ of
    (2−α)/(2+α) and (2+α)/(2−α); (−inf, inf) for α ≥ 2."""
    a = np.asarray(alpha, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        hi = np.where(a < 2, 20 * np.log10((2 + a) / np.where(a < 2, 2 - a, 1.0)), np.inf)
    return -hi, hi


def disk_phase_deg(alpha):
    """[deg] ± phase of a symmetric disk margin α: 2 atan(α/2)."""
    return np.degrees(2 * np.arctan(np.asarray(alpha, float) / 2))


@functools.partial(jax.jit, static_argnames=("cfg",))
def _response_jit(model, gains, cfg, op, f_hz):
    return loop_at_a_time(frequency_response(input_loop(model, gains, cfg, op=op), f_hz, cfg.L))


def loop_response(model, gains, cfg: RolloutConfig, *, op, f_hz) -> np.ndarray:
    """(F, n) complex loop-at-a-time L_j(e^{i 2π f L}) at one operating point (a Bode or Nyquist
    plot's data). Host-side."""
    return np.asarray(_response_jit(model, gains, cfg, op, jnp.asarray(f_hz)))
