"""Stability of the discrete closed loop: linearise one control period along the task.

One control period maps the loop state x(k) = (plant q, v, P_L, x_v; controller memory u(k−1),
e(k−1), e(k−2), e(k−3), …) to x(k+1): measure, control law (with its one sample of delay),
valve, plant over L (``rollout.control_step`` and ``rollout.plant_step``, the very functions the
rollout runs). Its Jacobian A_k = ∂x(k+1)/∂x(k), taken with ``jax.jacfwd`` at an operating point
of the task, is the one-period map of the linearised loop there; the loop is locally stable at
that point when the spectral radius ρ(A_k) = max |λ(A_k)| is below 1 (frozen-time analysis:
the reference moves slowly against the loop's modes, 5 deg/s against modes of 5-50 Hz).

Operating points (``operating_points``): at P instants of the reference the arm is exactly on it,
q = q_d, v = q̇_d, pressures producing the torque of inverse dynamics (RNEA + viscous + friction,
with the efficiency of the power direction), the spool opening whose flow carries v plus the
leakage, the tracking errors zero and u(k−1) the current of that opening. They depend on the
plant and the task only, not on the gains, so the spectral radius is a smooth function of the
gains (``margin`` is differentiable and can sit in a tuning loss).

What is linearised: the plant of ``cfg.plant`` without dead zone, hysteresis and friction. The
dead zone's and the play's slope is zero inside the band, which would hide every instability
(outside it is one: the large-signal loop that diverges); friction's Stribeck branch has a
negative slope at task speeds, which makes a light joint (J6: 0.64 kg m²) look violently unstable
(ρ 1.2–1.7) where the nonlinear loop only sticks and slips in a bounded cycle. These three make
limit cycles, not divergence; the certificate is about the loop that can diverge. The valve's
cycles (play and dead zone) are predicted by harmonic balance in ``hydrojax.analysis.hunting``.
Saturation is inactive at the operating points. The encoder's quantisation passes with its
straight-through slope 1 (``sensors``); noise is zero.

Margins (``analyse``): the gain margin is the largest factor κ on m̄ (or on all three knobs
m̄, ζ, ω_n together) keeping every ρ(A_k) < 1; the delay margin is the number of extra samples
of delay between the controller and the valve that the loop tolerates.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import hydraulics
from hydrojax.analysis.operating import (DEFAULT_POINTS, OperatingPoint, analysis_config, operating_point,
                                         operating_points, point_indices)
from hydrojax.controllers import ControllerState, Gains, make_controller
from hydrojax.rollout import RolloutConfig, control_step, plant_step
from hydrojax.types import Model


# --- the one-period map -------------------------------------------------------------------------

def _state_fields(cfg: RolloutConfig):
    """Static: the loop-state parts that are states of the linear map (x_v with the spool lag;
    the position-form PID's integral; the acceleration filter of 'tdc_accel'; every other
    controller memory field). Unused parts (x_v
    without lag, the integral of the velocity forms) would only add eigenvalues at exactly 1."""
    plant = ("q", "v", "P_L") + (("x_v",) if cfg.plant.spool_lag else ())
    used = {"integ": cfg.controller == "pid_position", "acc": cfg.controller == "tdc_accel"}
    ctrl = tuple(f for f in ControllerState._fields if used.get(f, True))
    return plant, ctrl


def _pack(parts, fields):
    return jnp.concatenate([jnp.ravel(getattr(parts, f)) for f in fields])


def _unpack(x, like, fields, offset):
    out = {}
    for f in fields:
        n = jnp.size(getattr(like, f))
        out[f] = x[offset : offset + n].reshape(jnp.shape(getattr(like, f)))
        offset += n
    return like._replace(**out), offset


def _initial_memory(model, gains, cfg, op: OperatingPoint):
    init, _ = make_controller(cfg.controller, cfg.accel_filter_hz)
    z = jnp.zeros_like(op.q_d)
    return init(gains, cfg.L, z, op.u0)


def period_map(model: Model, gains: Gains, cfg: RolloutConfig, *, op: OperatingPoint, delay: int = 0):
    """(f, x0): the one-period map x(k) → x(k+1) of the loop as a function of a flat state vector
    (m,), and the operating point's state x0. ``delay``: extra samples between controller and
    valve (a FIFO of ``delay`` currents, part of the state)."""
    cfg = analysis_config(cfg)
    pf, cf = _state_fields(cfg)
    ctrl0 = _initial_memory(model, gains, cfg, op)
    n = op.q_d.shape[-1]
    buf0 = jnp.broadcast_to(op.u0, (delay, n))
    hys0 = op.u0

    def f(x):
        s, o = _unpack(x, op.plant, pf, 0)
        c, o = _unpack(x, ctrl0, cf, o)
        buf = x[o : o + delay * n].reshape(delay, n)
        u, c = control_step(model, gains, cfg, plant_state=s, ctrl=c, q_d=op.q_d, noise=None)
        if delay:
            u, buf = buf[0], jnp.concatenate([buf[1:], u[None]])
        s, _ = plant_step(model, cfg, s, hys=hys0, u=u)
        return jnp.concatenate([_pack(s, pf), _pack(c, cf), jnp.ravel(buf)])

    x0 = jnp.concatenate([_pack(op.plant, pf), _pack(ctrl0, cf), jnp.ravel(buf0)])
    return f, x0


def jacobian(model: Model, gains: Gains, cfg: RolloutConfig, op: OperatingPoint, delay: int = 0):
    """(m, m) A = ∂x(k+1)/∂x(k) of the one-period map at one operating point (forward mode)."""
    f, x0 = period_map(model, gains, cfg, op=op, delay=delay)
    return jax.jacfwd(f)(x0)


def jacobians(model, gains, cfg, *, ops: OperatingPoint, delay: int = 0):
    """(P, m, m) A_k at every operating point of the batch ``ops``."""
    return jax.vmap(lambda op: jacobian(model, gains, cfg, op, delay))(ops)


def eigenvalues(model, gains, cfg, ops: OperatingPoint, delay: int = 0):
    """(P, m) complex eigenvalues of A_k at every operating point of the batch ``ops``."""
    return jnp.linalg.eigvals(jacobians(model, gains, cfg, ops=ops, delay=delay))


def spectral_radii(model, gains, cfg, ops: OperatingPoint, delay: int = 0):
    """(P,) ρ(A_k) = max |λ(A_k)| per operating point."""
    return jnp.max(jnp.abs(eigenvalues(model, gains, cfg, ops, delay)), axis=-1)


def _balance(A, sweeps: int = 12):
    """(m,) diagonal scaling d with D⁻¹ |A| D balanced, every state's off-diagonal row and column
    sums equal (Osborne's iteration, all states at once). The loop's states are in rad, Pa, m
    and mA, so A's entries span many decades; a product of such matrices keeps the small modes'
    digits only in states of comparable scale."""
    off = jnp.abs(A) * (1.0 - jnp.eye(A.shape[-1], dtype=A.dtype))

    def sweep(_, d):
        B = off * d[None, :] / d[:, None]
        r, c = B.sum(axis=1), B.sum(axis=0)
        ok = (r > 0) & (c > 0)  # a state without off-diagonal entries keeps its scale (and a finite gradient)
        return d * jnp.sqrt(jnp.where(ok, r / jnp.where(ok, c, 1.0), 1.0))

    return jax.lax.fori_loop(0, sweeps, sweep, jnp.ones(A.shape[-1], A.dtype))


def _normalised(C, s):
    nrm = jnp.max(jnp.abs(C))
    nrm = jnp.where(nrm > 0, nrm, 1.0)
    return C / nrm, s + jnp.log(nrm)


def _log_power(B, n: int):
    """B^n = e^s C for a static n ≥ 1 (repeated squaring, C rescaled after every product so
    that a fast mode over many periods neither overflows nor underflows): (C (m, m), s ())."""
    C, s = None, jnp.zeros((), B.dtype)
    P, sp = _normalised(B, jnp.zeros((), B.dtype))
    while n:
        if n & 1:
            C, s = (P, sp) if C is None else _normalised(P @ C, s + sp)
        n >>= 1
        if n:
            P, sp = _normalised(P @ P, 2.0 * sp)
    return C, s


def stretch_rate(As, periods: int):
    """() ρ̄ = ρ(Φ)^(1/N), the mean growth per period of the linearised time-varying loop over a
    stretch of the task: Φ = A_P^n ⋯ A_2^n A_1^n is the piecewise-frozen product of the
    one-period maps As (P, m, m) at P operating points in task order, each held for
    n = ``periods`` periods (N = P n in all).

    The worst frozen ρ(A_k) says whether the loop is unstable at some instant; ρ̄ says whether a
    perturbation grows over the stretch as a whole. A point past 1 for a short stretch while the
    rest contracts gives max ρ > 1 but ρ̄ < 1; stable points can also make a growing product
    (switched systems), which max ρ cannot see. For a task that repeats, over one repetition ρ̄
    is the Floquet multiplier of the frozen-point approximation of the loop's monodromy matrix.
    ρ(Φ) does not depend on the states' units (a similarity of every A_k); the factors are
    balanced once (``_balance``) and rescaled as they are multiplied, so N may be large."""
    d = _balance(jnp.sum(jnp.abs(As), axis=0))
    Bs = As * d[None, None, :] / d[None, :, None]

    def step(carry, B):
        Phi, s = carry
        C, sc = _log_power(B, periods)
        return _normalised(C @ Phi, s + sc), None

    m = As.shape[-1]
    (Phi, s), _ = jax.lax.scan(step, (jnp.eye(m, dtype=As.dtype), jnp.zeros((), As.dtype)), Bs)
    log_rho = s + jnp.log(jnp.max(jnp.abs(jnp.linalg.eigvals(Phi))))
    return jnp.exp(log_rho / (periods * As.shape[0]))


def e_folding_s(modulus: float, L: float) -> float:
    """[s] time in which a mode of modulus |λ| per period L decays (|λ| < 1) or grows (> 1) by
    e: L / |ln |λ||, inf at |λ| = 1 (or 0)."""
    return float(L / abs(np.log(modulus))) if 0 < modulus != 1 else float("inf")


def periods_per_point(K: int, n_points: int) -> int:
    """Periods each of ``point_indices(K, n_points)`` stands for in ``stretch_rate`` (≥ 1)."""
    return max(1, int(round(K / len(point_indices(K, n_points)))))


def margin(model, gains, cfg, ops: OperatingPoint, temperature: float = 1e-5):
    """() smooth, differentiable stability margin 1 − smax_k ρ(A_k): positive when stable.

    smax is the log-sum-exp over all eigenvalue moduli of all points at ``temperature`` (an upper
    bound of max ρ by at most temperature·log(P m), 7e-5 for 24 points of 48 states at the default
    1e-5: the loop's margins are of order 1e-4 in ρ at 1 kHz, so a looser smooth max would demand
    the impossible); differentiable in the gains and in every plant parameter (eigenvalue
    derivatives, distinct eigenvalues)."""
    lam = jnp.abs(eigenvalues(model, gains, cfg, ops))
    return 1.0 - temperature * jax.nn.logsumexp(lam.ravel() / temperature)


def radii_and_rate(model, gains, cfg, ops: OperatingPoint, periods: int):
    """((P,) ρ(A_k), () ``stretch_rate`` of the same maps held ``periods`` periods each): the
    frozen and the piecewise-frozen verdict from one batch of Jacobians."""
    As = jacobians(model, gains, cfg, ops=ops)
    return jnp.max(jnp.abs(jnp.linalg.eigvals(As)), axis=-1), stretch_rate(As, periods)


_radii_jit = jax.jit(spectral_radii, static_argnames=("cfg", "delay"))
_radii_rate_jit = jax.jit(radii_and_rate, static_argnames=("cfg", "periods"))
_eig_jit = jax.jit(eigenvalues, static_argnames=("cfg", "delay"))


def _scaled(gains: Gains, kappa: float, which: str) -> Gains:
    if which == "m_bar":
        return gains._replace(m_bar=gains.m_bar * kappa)
    return gains._replace(m_bar=gains.m_bar * kappa, zeta=gains.zeta * kappa, omega_n=gains.omega_n * kappa)


def gain_margin(model, gains, cfg, *, ops, which: str = "m_bar", kappa_max: float = 100.0, grid: int = 41,
                bisect: int = 10) -> float:
    """Largest κ ≥ 1 (or < 1 when the gains are unstable already) such that every ρ(A_k) < 1 for
    all factors in [1, κ] on m̄ (``which='m_bar'``) or on all three knobs (``which='all'``).
    Host-side: a log grid from 1/κ_max to κ_max, then bisection on the first crossing (a grid step
    is ×1.12 at the defaults; 10 halvings of its logarithm leave κ to ×1.0001). Returns
    κ_max (as a lower bound) when no crossing is found up to it."""
    if which not in ("m_bar", "all"):
        raise ValueError(f"which must be 'm_bar' or 'all', got {which!r}")
    rmax = lambda k: float(jnp.max(_radii_jit(model, _scaled(gains, k, which), cfg, ops)))  # noqa: E731
    stable = rmax(1.0) < 1.0
    ks = np.geomspace(1.0, kappa_max if stable else 1.0 / kappa_max, grid)[1:]
    prev = 1.0
    for k in ks:
        if (rmax(k) < 1.0) != stable:
            lo, hi = prev, k  # stable side, unstable side (or the reverse)
            for _ in range(bisect):
                mid = float(np.sqrt(lo * hi))
                if (rmax(mid) < 1.0) == stable:
                    lo = mid
                else:
                    hi = mid
            return lo if stable else hi
        prev = k
    return float(ks[-1])


def _blocks(model, gains, cfg, op: OperatingPoint):
    """Jacobian blocks of one period at an operating point, with the valve current as an input:
    x = (plant, controller memory) → (u_k, memory′) and (plant, u_applied) → plant′. Returns
    (Jc (n + m_c, m), Jp (m_p, m_p + n)) with m = m_p + m_c, for ``delay_radius``."""
    cfg = analysis_config(cfg)
    pf, cf = _state_fields(cfg)
    ctrl0 = _initial_memory(model, gains, cfg, op)
    n = op.q_d.shape[-1]

    def ctrl_part(x):
        s, o = _unpack(x, op.plant, pf, 0)
        c, _ = _unpack(x, ctrl0, cf, o)
        u, c = control_step(model, gains, cfg, plant_state=s, ctrl=c, q_d=op.q_d, noise=None)
        return jnp.concatenate([u, _pack(c, cf)])

    def plant_part(xu):
        s, o = _unpack(xu, op.plant, pf, 0)
        s, _ = plant_step(model, cfg, s, hys=op.u0, u=xu[o : o + n])
        return _pack(s, pf)

    xp = _pack(op.plant, pf)
    x0 = jnp.concatenate([xp, _pack(ctrl0, cf)])
    return jax.jacfwd(ctrl_part)(x0), jax.jacfwd(plant_part)(jnp.concatenate([xp, op.u0]))


_blocks_jit = jax.jit(jax.vmap(_blocks, in_axes=(None, None, None, 0)), static_argnames=("cfg",))


def delay_radius(Jc, Jp, n: int, *, delay: int) -> float:
    """Host-side ρ of the loop with ``delay`` extra samples between controller and valve, built
    from the blocks of ``_blocks`` (numpy): plant′ = Jp_x plant + Jp_u b₁, bᵢ′ = bᵢ₊₁, b_d′ = u_k."""
    Jc, Jp = np.asarray(Jc), np.asarray(Jp)
    mp = Jp.shape[0]
    m = Jc.shape[1]
    Jpx, Jpu = Jp[:, :mp], Jp[:, mp:]
    Ju, Jmem = Jc[:n], Jc[n:]
    size = m + delay * n
    A = np.zeros((size, size))
    if delay == 0:
        A[:mp, :m] = Jpu @ Ju
        A[:mp, :mp] += Jpx
    else:
        A[:mp, :mp] = Jpx
        A[:mp, m : m + n] = Jpu
        for i in range(delay - 1):
            A[m + i * n : m + (i + 1) * n, m + (i + 1) * n : m + (i + 2) * n] = np.eye(n)
        A[m + (delay - 1) * n :, :m] = Ju
    A[mp:m, :m] = Jmem
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def delay_margin(model, gains, cfg, *, ops, max_delay: int = 20) -> int:
    """Extra samples of controller-to-valve delay the loop tolerates (every ρ < 1 at every point);
    −1 when it is unstable without extra delay; ``max_delay`` when stable up to it. One compiled
    pair of Jacobian blocks per point; the delayed loops are assembled and solved in numpy."""
    Jc, Jp = _blocks_jit(model, gains, cfg, ops)
    Jc, Jp = np.asarray(Jc), np.asarray(Jp)
    n = int(np.asarray(ops.q_d).shape[-1])
    for d in range(0, max_delay + 1):
        if max(delay_radius(Jc[i], Jp[i], n, delay=d) for i in range(Jc.shape[0])) >= 1.0:
            return d - 1
    return max_delay


_LABELS = {"u_prev": "u(k-1)", "e1": "e(k-1)", "e2": "e(k-2)", "e3": "e(k-3)", "integ": "integral", "acc": "acc"}


def state_labels(cfg: RolloutConfig, joint_names, delay: int = 0) -> list:
    """(m,) names of the states of ``period_map``'s flat vector, in its order ("J5 e(k-2)", …):
    the plant's q, v, P_L (x_v), the controller memory, the FIFO of ``delay`` currents."""
    pf, cf = _state_fields(analysis_config(cfg))
    fields = list(pf) + [_LABELS.get(f, f) for f in cf] + [f"u FIFO {d + 1}" for d in range(delay)]
    return [f"{j} {f}" for f in fields for j in joint_names]


def participation_factors(A):
    """(λ, p): the eigenvalue of largest modulus of A (m, m) and the participation factors of its
    mode in the states, p_i = |w_i v_i| / Σ_j |w_j v_j| (m,), v and w its right and left
    eigenvectors. The products w_i v_i do not change when a state is rescaled (v_i → s v_i,
    w_i → w_i / s), so p says which states carry the mode whatever their units (Pa, rad, mA);
    Σ_i w_i v_i = 1 with w the row of V⁻¹. Host-side (numpy)."""
    lam, V = np.linalg.eig(np.asarray(A))
    i = int(np.argmax(np.abs(lam)))
    p = np.abs(np.linalg.inv(V)[i] * V[:, i])
    return complex(lam[i]), p / p.sum()


def dominant_mode(model, gains, cfg, *, op: OperatingPoint, joint_names=None, states: int = 4) -> dict:
    """The eigenvalue of largest modulus at one operating point: modulus, e-folding time [s],
    frequency [Hz], damping ratio of the equivalent continuous pole, the joints that move most in its eigenvector
    (share of |q component| scaled by each joint's no-load speed, largest first), and the
    ``states`` loop states with the largest participation factors (``participation_factors``)."""
    A = np.asarray(jax.jit(jacobian, static_argnames=("cfg", "delay"))(model, gains, cfg, op))
    lam, W = np.linalg.eig(A)
    i = int(np.argmax(np.abs(lam)))
    z = complex(lam[i])
    L = cfg.L
    s = np.log(z) / L if z != 0 else complex(-np.inf, 0)
    n = op.q_d.shape[-1]
    vmax = np.asarray(hydraulics.no_load_speed(model.hyd))
    share = np.abs(W[n : 2 * n, i]) / vmax  # velocity part of the mode, relative to each joint's speed scale
    share = share / share.max() if share.max() > 0 else share
    names = list(joint_names) if joint_names is not None else [f"J{j + 1}" for j in range(n)]
    order = np.argsort(-share)
    _, p = participation_factors(A)
    labels = state_labels(cfg, names)
    return {
        "modulus": float(abs(z)),
        "e_folding_s": e_folding_s(abs(z), L),
        "frequency_hz": float(abs(np.angle(z)) / (2 * np.pi * L)),
        "damping_ratio": float(-s.real / abs(s)) if np.isfinite(abs(s)) and abs(s) > 0 else None,
        "joints": [names[j] for j in order if share[j] >= 0.3],
        "participation": {names[j]: float(share[j]) for j in order},
        "states": {labels[k]: float(p[k]) for k in np.argsort(-p)[:states]},
    }


def analyse(model, gains, q_d, cfg: RolloutConfig, n_points: int = DEFAULT_POINTS, margins: bool = True,
            joint_names=None, dt: float | None = None) -> dict:
    """Host-side stability report of a gain set on a task (float64 recommended).

    q_d: (K+1, n) joint references. Returns a dict: points (period indices), t_s, rho (P,),
    rho_max, worst (index, t_s, dominant mode), stable (every ρ < 1), margin (1 − max ρ), and with
    ``margins``: gain_margin_m_bar, gain_margin_all, delay_margin_samples. ``stable`` is the frozen
    verdict (every point); rate_task, the piecewise-frozen product's mean growth per period over
    the task (``stretch_rate``), says whether a perturbation grows over the task as a whole.
    Raises ValueError when the one-period map is not finite at some point."""
    idx = point_indices(q_d.shape[0] - 1, n_points)
    ops = operating_points(model, q_d, cfg, n_points=n_points)
    rho, rate = _radii_rate_jit(model, gains, cfg, ops, periods_per_point(q_d.shape[0] - 1, n_points))
    rho = np.asarray(rho)
    bad = np.flatnonzero(~np.isfinite(rho))
    if bad.size:
        raise ValueError(f"the linearised loop is not finite at {bad.size} of {len(rho)} operating points (the first "
                         f"at t = {idx[bad[0]] * cfg.L:.2f} s): the plant or the gains give a non-finite one-period map "
                         "there, so no spectral radius can be read")
    w = int(np.argmax(rho))
    op_w = jax.tree.map(lambda x: x[w], ops)
    lam = np.asarray(_eig_jit(model, gains, cfg, jax.tree.map(lambda x: x[w : w + 1], ops)))[0]
    out = {
        "points": idx.tolist(),
        "t_s": (idx * cfg.L).tolist(),
        "rho": rho.tolist(),
        "rho_max": float(rho.max()),
        "margin": float(1.0 - rho.max()),
        "stable": bool(rho.max() < 1.0),
        # the mean growth per period over the whole task (``stretch_rate`` of the points' maps)
        "rate_task": float(rate),
        "rate_e_folding_s": e_folding_s(float(rate), cfg.L),
        "worst": {"point": int(idx[w]), "t_s": float(idx[w] * cfg.L),
                  "mode": dominant_mode(model, gains, cfg, op=op_w, joint_names=joint_names)},
        "eigenvalues_worst": {"re": lam.real.tolist(), "im": lam.imag.tolist()},
        "state_size": int(lam.shape[0]),
        "plant": {k: v for k, v in vars(analysis_config(cfg).plant).items()},
    }
    if margins:
        out["gain_margin_m_bar"] = gain_margin(model, gains, cfg, ops=ops, which="m_bar")
        out["gain_margin_all"] = gain_margin(model, gains, cfg, ops=ops, which="all")
        out["delay_margin_samples"] = delay_margin(model, gains, cfg, ops=ops)
    return out


__all__ = ["OperatingPoint", "operating_point", "operating_points", "point_indices", "period_map", "jacobian",
           "eigenvalues", "spectral_radii", "margin", "gain_margin", "delay_margin", "dominant_mode", "participation_factors",
           "state_labels", "analyse", "radii_and_rate", "jacobians", "e_folding_s",
           "analysis_config", "plant_rho_max", "delay_radius", "stretch_rate", "periods_per_point",
           "plant_rho_and_rate"]


def plant_rho_max(model, gains, q_d, *, cfg: RolloutConfig, n_points: int = 32):
    """() worst spectral radius ρ(A_k) of one plant along q_d (K+1, n), at its own ``n_points``
    operating points (a batch of plants: ``tuning.montecarlo.plants_rho_max``)."""
    ops = operating_points(model, q_d, cfg, n_points=n_points)
    return jnp.max(spectral_radii(model, gains, cfg, ops))


def plant_rho_and_rate(model, gains, q_d, *, cfg: RolloutConfig, n_points: int = 32):
    """(() worst spectral radius, () ``stretch_rate``) of one plant along q_d (K+1, n), both from
    one batch of Jacobians at its own ``n_points`` operating points."""
    ops = operating_points(model, q_d, cfg, n_points=n_points)
    rho, rate = radii_and_rate(model, gains, cfg, ops, periods_per_point(q_d.shape[0] - 1, n_points))
    return jnp.max(rho), rate
