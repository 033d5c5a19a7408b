"""Loop margins at the valve inputs: gain and phase margins per joint, and the MIMO disk margin.

The loop and its frequency response are ``hydrojax.analysis.response``'s (the loop at the valve inputs,
G, L_i = −G, the input sensitivity S).

Loop-at-a-time (``loop_at_a_time``): the loop broken at joint j's valve current, the others
closed, is the scalar L_j = 1/S_jj − 1 (the Schur complement of the other loops; Skogestad &
Postlethwaite, "Multivariable feedback control", 2nd ed., sec. 9.1). Its margins, read as a
data sheet reads them (``crossovers``):
  - gain margin [dB] = −20 log₁₀ |L_j| at a phase crossover (arg L_j = −180°: Im L_j = 0 with
    Re L_j < 0); the smallest positive one is the factor by which the joint's loop gain may grow,
    a negative one (a crossover where |L_j| > 1) the factor by which it may shrink (the
    TDC-PID on a valve is a type-2 loop: an integrator in the plant, current → flow → speed, and
    one in the velocity-form controller, so the Nyquist curve starts at −180° and a reduced gain
    can destabilise it as well);
  - phase margin [deg] = 180° + arg L_j at a gain crossover |L_j| = 1, the frequency of that
    crossover [Hz] beside it; of several crossovers (hydraulic resonances) the one of smallest |PM|.
These are margins of the closed loop only when it is stable (every |λ(A + BC)| < 1): the report
flags the points where it is not.

Disk margin: the symmetric (σ = 0) disk margin at the valve inputs (Seiler,
Packard & Gahinet 2020, "An introduction to disk margins", IEEE Control Systems 40(5)): the loop
stays stable for every simultaneous, independent perturbation of the n input channels by factors
f_j = (1 + δ_j/2)/(1 − δ_j/2), |δ_j| < α, with α = 1 / max_ω μ(S − I/2) (μ for a diagonal complex
Δ). μ is bounded above by σ̄(D (S − I/2) D⁻¹) for every positive diagonal D (D from Osborne's
balancing, ``stability._balance``, or the identity, whichever is lower), so the α reported is a
guaranteed lower bound of the margin (at the frequencies evaluated). The loop-at-a-time disk
margin of joint j is α_j = 1/max_ω |S_jj − 1/2|, and α ≤ α_j. A disk margin α is the gain interval
[(2−α)/(2+α), (2+α)/(2−α)] with the phase ±2 atan(α/2) (``disk_gain_db``, ``disk_phase_deg``).

Smooth versions for tuning losses: ``hydrojax.analysis.smooth_margins``.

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
from hydrojax.analysis.response import (
    InputLoop,
    closed_loop,
    disk_gain_db,
    disk_peaks,
    disk_phase_deg,
    frequency_grid,
    frequency_response,
    input_loops,
    loop_at_a_time,
)
from hydrojax.controllers import Gains
from hydrojax.rollout import RolloutConfig
from hydrojax.types import Model

#                   resonance of damping 0.05 spans some 7 points of its half-power band)
MAX_CROSSOVERS = 8  # crossovers of each kind kept per loop (the lowest in frequency)
NEWTON = 8  # Newton steps refining a crossover from the grid's linear interpolation


# --- crossovers -----------------------------------------------------------------------------------

class Crossovers(NamedTuple):
    """The crossovers of n loop-at-a-time loops (a batch adds leading axes), at most K of each kind
    (the lowest in frequency), padded; ``*_valid`` marks the real ones."""

    gain_f: jax.Array  # (n, K) [Hz] gain crossovers |L_j| = 1
    gain_L: jax.Array  # (n, K) complex L_j there
    gain_valid: jax.Array  # (n, K) bool
    phase_f: jax.Array  # (n, K + 1) [Hz] phase crossovers arg L_j = −180° (the last: the Nyquist frequency)
    phase_L: jax.Array  # (n, K + 1) complex L_j there
    phase_valid: jax.Array  # (n, K + 1) bool
    truncated: jax.Array  # (n,) bool: a loop had more than K crossovers of a kind (the highest left out)


def _lj_at(loop, f_hz, L):
    return loop_at_a_time(frequency_response(loop, f_hz, L))


def _brackets(h, K):
    """Indices i (K,) of the first K sign changes of h (F,) between i and i+1 (the last point left
    out), with their validity."""
    change = (jnp.sign(h[:-2]) * jnp.sign(h[1:-1]) < 0) & jnp.isfinite(h[:-2]) & jnp.isfinite(h[1:-1])
    (idx,) = jnp.nonzero(change, size=K, fill_value=0)
    valid = jnp.arange(K) < jnp.sum(change)
    return idx, valid, jnp.sum(change) > K


def _gain_fn(Lj):
    return jnp.log(jnp.abs(Lj))


def _phase_fn(Lj):
    return Lj.imag / jnp.abs(Lj)  # sin(arg L_j): zero at ±180° (and at 0°)


def _refine(loop, L, x_lo, x_hi, h_lo, h_hi, joint, fn, steps: int = NEWTON):
    """Roots x [log Hz] (N,) of fn(L_joint(e^x)) in the brackets [x_lo, x_hi] (N,) by safeguarded
    Newton from the secant point; the last step carries the implicit derivative (the iterate
    before it holds no gradient). Returns x (N,)."""
    def h(x):  # (N,) fn of L_j at f = e^x, each entry its own joint
        Lj = _lj_at(loop, jnp.exp(x), L)
        return fn(jnp.take_along_axis(Lj, joint[:, None], axis=1)[:, 0])

    def newton(x):
        val, der = jax.jvp(h, (x,), (jnp.ones_like(x),))
        return x - val / jnp.where(der != 0, der, 1.0), val

    x = x_lo - h_lo * (x_hi - x_lo) / jnp.where(h_hi != h_lo, h_hi - h_lo, 1.0)
    x = jax.lax.stop_gradient(jnp.clip(x, x_lo, x_hi))
    lo, hi, slo = x_lo, x_hi, jnp.sign(h_lo)

    def body(_, c):
        x, lo, hi = c
        xn, val = newton(x)
        same = jnp.sign(val) == slo  # the root lies above x
        lo, hi = jnp.where(same, x, lo), jnp.where(same, hi, x)
        inside = (xn > lo) & (xn < hi)
        return jnp.where(inside, xn, 0.5 * (lo + hi)), lo, hi

    x, _, _ = jax.lax.fori_loop(0, steps, body, (x, lo, hi))
    x = jax.lax.stop_gradient(x)
    return newton(x)[0]  # value x (converged), derivative −∂h/∂θ / ∂h/∂x: the implicit function's


def crossovers(loop: InputLoop, f_hz, L, *, max_crossovers: int = MAX_CROSSOVERS) -> Crossovers:
    """``Crossovers`` of the n loop-at-a-time loops of one ``InputLoop`` on the grid f_hz (F,)
    [Hz] (ending at the Nyquist frequency, ``frequency_grid``): brackets from the grid, refined by
    Newton's method (``NEWTON`` steps); differentiable in the loop's matrices."""
    K = max_crossovers
    f = jnp.asarray(f_hz, loop.A.dtype)
    x = jnp.log(f)
    Lg = jax.lax.stop_gradient(_lj_at(loop, f, L))  # (F, n)
    n = Lg.shape[1]
    joints = jnp.repeat(jnp.arange(n), K)

    def kind(fn, keep):
        hgrid = fn(Lg)  # (F, n)
        idx, valid, more = jax.vmap(lambda hj: _brackets(hj, K), in_axes=1)(hgrid)  # (n, K)
        i = idx.ravel()
        hl, hh = hgrid[i, joints], hgrid[i + 1, joints]
        xr = _refine(loop, L, x[i], x[i + 1], hl, hh, joints, fn)
        fr = jnp.exp(xr)
        Lr = jnp.take_along_axis(_lj_at(loop, fr, L), joints[:, None], axis=1)[:, 0]
        valid = valid.ravel() & keep(Lr) & jnp.isfinite(xr)
        return fr.reshape(n, K), Lr.reshape(n, K), valid.reshape(n, K), more

    gf, gL, gv, gmore = kind(_gain_fn, lambda Lr: jnp.ones(Lr.shape, bool))
    pf, pL, pv, pmore = kind(_phase_fn, lambda Lr: Lr.real < 0)
    # the Nyquist frequency (z = −1, L_j real): a phase crossover when L_j < 0 there
    LN = _lj_at(loop, f[-1:], L)[0]  # (n,)
    pf = jnp.concatenate([pf, jnp.broadcast_to(f[-1], (n, 1))], axis=1)
    pL = jnp.concatenate([pL, LN[:, None]], axis=1)
    pv = jnp.concatenate([pv, (LN.real < 0)[:, None]], axis=1)
    return Crossovers(gf, gL, gv, pf, pL, pv, gmore | pmore)


def phase_margin_deg(Lj):
    """[deg] 180° + arg L_j, wrapped to (−180°, 180°] (at a gain crossover: the phase margin)."""
    pm = 180.0 + jnp.degrees(jnp.angle(Lj))
    return jnp.where(pm > 180.0, pm - 360.0, pm)


def gain_margin_db(Lj):
    """[dB] −20 log₁₀ |L_j| (at a phase crossover: the gain margin; negative when |L_j| > 1)."""
    return -20.0 * jnp.log10(jnp.abs(Lj))


# --- peaks of the disk-margin functions -----------------------------------------------------------

def _peak_values(loop, f_hz, L):
    """(N, n + 1) at f_hz (N,): the μ bound of S − I/2 and |S_jj − 1/2| per joint."""
    mu, mjj = disk_peaks(frequency_response(loop, f_hz, L))
    return jnp.concatenate([mu[:, None], mjj], axis=1)


def _golden_peaks(loop, f_hz, L, grid_values, steps: int = 40):
    """(n + 1,) maxima over frequency of the ``_peak_values`` columns and their frequencies [Hz]:
    the grid's maximum, refined by golden-section search over its two neighbouring intervals."""
    x = jnp.log(jnp.asarray(f_hz, loop.A.dtype))
    F, c = grid_values.shape
    i = jnp.argmax(grid_values, axis=0)  # (c,)
    a, b = x[jnp.maximum(i - 1, 0)], x[jnp.minimum(i + 1, F - 1)]
    cols = jnp.arange(c)
    g = (np.sqrt(5.0) - 1.0) / 2.0

    def val(xx):
        return jnp.take_along_axis(_peak_values(loop, jnp.exp(xx), L), cols[:, None], axis=1)[:, 0]

    def body(_, s):
        a, b = s
        x1, x2 = b - g * (b - a), a + g * (b - a)
        left = val(x1) > val(x2)
        return jnp.where(left, a, x1), jnp.where(left, x2, b)

    a, b = jax.lax.fori_loop(0, steps, body, (a, b))
    xm = 0.5 * (a + b)
    vm = val(xm)
    vg = grid_values[i, cols]
    better = vm > vg
    return jnp.where(better, vm, vg), jnp.exp(jnp.where(better, xm, x[i]))


# --- one operating point, all at once ---------------------------------------------------------------

class PointMargins(NamedTuple):
    """Everything ``loop_margins`` reads at one operating point (a batch adds a leading axis P)."""

    rho: jax.Array  # () spectral radius of the closed loop A + BC
    disk: jax.Array  # (n + 1,) peaks: μ bound of S − I/2 (the MIMO disk margin is 1/it), then |S_jj − 1/2|
    disk_f: jax.Array  # (n + 1,) [Hz] their frequencies
    x: Crossovers  # the loop-at-a-time crossovers


def point_margins(loop: InputLoop, f_hz, L, *, max_crossovers: int = MAX_CROSSOVERS) -> PointMargins:
    """``PointMargins`` of one ``InputLoop`` on the grid f_hz (F,) [Hz]."""
    f = jnp.asarray(f_hz, loop.A.dtype)
    peaks, peaks_f = _golden_peaks(loop, f, L, _peak_values(loop, f, L))
    rho = jnp.max(jnp.abs(jnp.linalg.eigvals(closed_loop(loop))))
    return PointMargins(rho, peaks, peaks_f, crossovers(loop, f, L, max_crossovers=max_crossovers))


@functools.partial(jax.jit, static_argnames=("cfg", "max_crossovers"))
def _points_jit(model, gains, cfg, ops, f_hz, max_crossovers):
    loops = input_loops(model, gains, cfg, ops)
    return jax.lax.map(lambda lp: point_margins(lp, f_hz, cfg.L, max_crossovers=max_crossovers), loops)


def _none(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _joint_margins(pm: PointMargins, j: int, p: int) -> dict:
    """The margins of loop j at point p, host-side (numpy fields of a batched ``PointMargins``)."""
    X = pm.x
    gv, pv = np.asarray(X.gain_valid[p, j]), np.asarray(X.phase_valid[p, j])
    gf, gL = np.asarray(X.gain_f[p, j])[gv], np.asarray(X.gain_L[p, j])[gv]
    pf, pL = np.asarray(X.phase_f[p, j])[pv], np.asarray(X.phase_L[p, j])[pv]
    pms = np.asarray(phase_margin_deg(jnp.asarray(gL))) if gL.size else np.zeros(0)
    gms = -20 * np.log10(np.abs(pL)) if pL.size else np.zeros(0)
    out = {"gm_db": None, "gm_f_hz": None, "gm_reduction_db": None, "gm_reduction_f_hz": None,
           "pm_deg": None, "fc_hz": None}
    up, down = gms > 0, gms < 0
    if up.any():
        k = int(np.flatnonzero(up)[np.argmin(gms[up])])
        out["gm_db"], out["gm_f_hz"] = float(gms[k]), float(pf[k])
    if down.any():
        k = int(np.flatnonzero(down)[np.argmax(gms[down])])
        out["gm_reduction_db"], out["gm_reduction_f_hz"] = float(gms[k]), float(pf[k])
    if pms.size:
        k = int(np.argmin(np.abs(pms)))
        out["pm_deg"], out["fc_hz"] = float(pms[k]), float(gf[k])
    alpha = 1.0 / float(pm.disk[p, 1 + j])
    lo, hi = disk_gain_db(alpha)
    out.update({
        "disk_margin": alpha, "disk_f_hz": float(pm.disk_f[p, 1 + j]),
        "disk_gain_db": [_none(lo), _none(hi)], "disk_phase_deg": float(disk_phase_deg(alpha)),
        "gain_crossovers": [{"f_hz": float(f), "pm_deg": float(m)} for f, m in zip(gf, pms)],
        "phase_crossovers": [{"f_hz": float(f), "gm_db": float(g)} for f, g in zip(pf, gms)],
        "truncated": bool(np.asarray(X.truncated[p, j])),
    })
    return out


def _check_grid(f_hz, L):
    f_hz = np.asarray(f_hz, float)
    if f_hz.ndim != 1 or f_hz.size < 3 or np.any(np.diff(f_hz) <= 0) or f_hz[0] <= 0:
        raise ValueError("f_hz must be an increasing grid of >= 3 positive frequencies [Hz]")
    if not np.isclose(f_hz[-1], 0.5 / L, rtol=1e-9):
        raise ValueError(f"f_hz must end at the Nyquist frequency 1/(2L) = {0.5 / L:g} Hz, got {f_hz[-1]:g}")
    return f_hz


def loop_margins(model: Model, gains: Gains, cfg: RolloutConfig, ops: stability.OperatingPoint, f_hz=None,
                 joint_names=None, max_crossovers: int = MAX_CROSSOVERS) -> dict:
    """Host-side report of the loop margins at every operating point of the batch ``ops``
    (``report`` of their ``input_loops``, in one compiled program). f_hz: (F,) [Hz] grid ending at
    the Nyquist frequency (default ``frequency_grid(cfg.L)``)."""
    f_hz = _check_grid(frequency_grid(cfg.L) if f_hz is None else f_hz, cfg.L)
    pm = _points_jit(model, gains, cfg, ops, jnp.asarray(f_hz), max_crossovers)
    return _report(jax.tree.map(np.asarray, pm), f_hz, joint_names)


@functools.partial(jax.jit, static_argnames=("max_crossovers",))
def _loops_jit(loops, f_hz, L, max_crossovers):
    return jax.lax.map(lambda lp: point_margins(lp, f_hz, L, max_crossovers=max_crossovers), loops)


def report(loops: InputLoop, L: float, f_hz=None, joint_names=None, max_crossovers: int = MAX_CROSSOVERS) -> dict:
    """Host-side report of the loop margins of a batch of ``InputLoop`` (leading axis P) with
    sampling time L [s] on the grid f_hz (F,) [Hz] (default ``frequency_grid(L)``).

    Returns a JSON-ready dict:
      - ``points``: P; ``grid``: the frequency grid's span and size; ``stable``: (P,) whether the
        closed loop is stable at each point (margins mean something only where it is);
      - ``disk_margin`` (P,): the MIMO symmetric disk margin α at the valve inputs (a lower bound,
        module doc), ``disk_f_hz`` (P,) where S − I/2 peaks;
      - ``joints``: per joint along the task (P each) ``gm_db``, ``gm_reduction_db``, ``pm_deg``,
        ``fc_hz``, ``disk_margin`` (loop-at-a-time α_j); None where a loop has no such crossover;
      - ``worst``: the point of the smallest disk margin (``index`` into the batch; the unstable
        points first), with the MIMO margin as gain interval [dB] and phase [deg], and per joint
        the margins there: ``gm_db`` (smallest positive) and ``gm_f_hz``, ``gm_reduction_db``
        (negative, closest to 0) and its frequency, ``pm_deg`` (smallest |PM|) and ``fc_hz``,
        ``disk_margin``, ``disk_gain_db``, ``disk_phase_deg``, every crossover listed;
      - ``min_along_task``: per joint the smallest gain margin, |phase margin| and α_j over the
        stable points, with the index of the point.
    Raises ValueError when the response is not finite (a closed-loop pole on the unit circle).
    """
    f_hz = _check_grid(frequency_grid(L) if f_hz is None else f_hz, L)
    pm = _loops_jit(loops, jnp.asarray(f_hz), L, max_crossovers)
    return _report(jax.tree.map(np.asarray, pm), f_hz, joint_names)


def _report(pm: PointMargins, f_hz, joint_names) -> dict:
    P, n = pm.x.gain_f.shape[:2]
    names = list(joint_names) if joint_names is not None else [f"J{j + 1}" for j in range(n)]
    if not np.all(np.isfinite(pm.disk)):
        raise ValueError("the loop's frequency response is not finite at some operating point (a closed-loop pole "
                         "on the unit circle, or a non-finite linearisation): no margin can be read")
    stable = pm.rho < 1.0
    alpha = 1.0 / pm.disk[:, 0]
    per = [[_joint_margins(pm, j, p) for j in range(n)] for p in range(P)]
    # the worst point: the smallest disk margin among the unstable points if any, else among all
    cand = np.flatnonzero(~stable) if (~stable).any() else np.arange(P)
    w = int(cand[np.argmin(alpha[cand])])
    lo, hi = disk_gain_db(alpha[w])
    along = {name: {k: [per[p][j][k] for p in range(P)] for k in ("gm_db", "gm_reduction_db", "pm_deg", "fc_hz",
                                                                   "disk_margin")}
             for j, name in enumerate(names)}

    def smallest(j, key, absolute=False):
        vals = [(abs(v) if absolute else v, p) for p in range(P) if stable[p]
                for v in [per[p][j][key]] if v is not None]
        return None if not vals else {"value": min(vals)[0] if not absolute else per[min(vals)[1]][j][key],
                                      "index": min(vals)[1]}

    return {
        "convention": "loop at joint j's valve current, the others closed; negative feedback L = -G; "
                      "GM = -20 log10|L| at arg L = -180 deg, PM = 180 deg + arg L at |L| = 1; "
                      "symmetric disk margin (sigma = 0) at the valve inputs, a lower bound from D-scaled mu",
        "points": P,
        "grid": {"f_min_hz": float(f_hz[0]), "f_max_hz": float(f_hz[-1]), "size": int(f_hz.size)},
        "stable": stable.tolist(),
        "all_stable": bool(stable.all()),
        "disk_margin": alpha.tolist(),
        "disk_f_hz": pm.disk_f[:, 0].tolist(),
        "joints": along,
        "worst": {"index": w, "stable": bool(stable[w]), "disk_margin": float(alpha[w]),
                  "disk_f_hz": float(pm.disk_f[w, 0]), "disk_gain_db": [_none(lo), _none(hi)],
                  "disk_phase_deg": float(disk_phase_deg(alpha[w])),
                  "joints": {name: per[w][j] for j, name in enumerate(names)}},
        "min_along_task": {name: {"gm_db": smallest(j, "gm_db"), "pm_deg": smallest(j, "pm_deg", True),
                                  "disk_margin": smallest(j, "disk_margin")} for j, name in enumerate(names)},
    }


# --- smooth margins for tuning losses ---------------------------------------------------------------


__all__ = ["InputLoop", "from_blocks", "balanced", "input_loop", "input_loops", "closed_loop", "frequency_grid",
           "frequency_response", "sensitivity", "loop_at_a_time", "mu_upper_bound", "disk_peaks", "disk_gain_db",
           "disk_phase_deg", "Crossovers", "crossovers", "phase_margin_deg", "gain_margin_db", "PointMargins",
           "point_margins", "loop_response", "loop_margins", "report", "disk_margin_smooth", "loop_disk_margins_smooth",
           "phase_margins_smooth", "gain_margins_smooth", "phase_and_gain_margins_smooth", "F_MIN", "PER_DECADE", "MAX_CROSSOVERS"]


def task_margins(model: Model, gains: Gains, cfg: RolloutConfig, *, q_d, n_points: int) -> dict:
    """``loop_margins`` of a gain set at ``n_points`` operating points of the joint references q_d
    (K+1, n) (those of ``hydrojax.analysis.stability.analyse``), with the points' times [s] added
    (``t_s``, and the worst point's) and the wall time [s] (compile included); {"error": why} when
    no margin can be read (a response that is not finite: a closed-loop pole on the unit circle)."""
    import time

    from hydrojax.analysis.operating import operating_points, point_indices

    idx = point_indices(q_d.shape[0] - 1, n_points)
    ops = operating_points(model, q_d, cfg, n_points=n_points)
    t0 = time.perf_counter()
    try:
        rep = loop_margins(model, gains, cfg, ops, joint_names=model.body.joint_names)
    except ValueError as err:
        return {"error": str(err)}
    rep["wall_s"] = time.perf_counter() - t0
    rep["t_s"] = (idx * cfg.L).tolist()
    rep["worst"]["t_s"] = float(idx[rep["worst"]["index"]] * cfg.L)
    for m in rep["min_along_task"].values():
        for v in m.values():
            if v is not None:
                v["t_s"] = float(idx[v["index"]] * cfg.L)
    return rep
