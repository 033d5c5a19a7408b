"""Identification of uncertain plant parameters from logged runs, by gradient descent through the
open-loop replay of the logged currents (multiple shooting), with Gauss-Newton intervals.

Model: the plant stage of the rollout, ``hydrojax.plant.valve_input`` then
``hydrojax.integrators.advance`` once per control period inside ``lax.scan``, driven by the
logged valve currents u_k (open loop: no controller). The log (``hydrojax.io.runlog``) is cut into
windows of W periods (multiple shooting); each window starts from the logged state at its first
row and predicts the next W rows:

    q    logged position;
    v    Savitzky-Golay derivative of the logged positions (local quadratic over ``sg_half``
         rows each side; encoder noise averages out);
    P_L  logged pressure where the log has it, else the pressure whose torque balances the
         inverse dynamics of the same local fit (q, v, a), viscous and Coulomb friction included:
         a function of the parameters, so it moves with them;
    x_v  spool at the command of the previous row (the spool-lag state, where that option is on);
    hys  the valve-play memory at the previous row's current.

Unknowns: log-factors θ on nominal values, value = nominal · exp(θ), for each name of ``PARAMS``
(per joint or one for the arm) or any Model leaf given as "hyd.tau_v", "nl.hysteresis", ...
θ is kept within ±``bound`` (log 20 by default) by a smooth clamp, so the optimiser cannot drive
the replay to a non-physical plant.

Each window also has start corrections (q, v, P_L and the valve-play memory, per joint) fitted
with the parameters: the logged start is noisy, and a start error that is not modelled biases
the parameters (a 2e-5 rad offset of q0 alone moved estimates by several of their σ).

Fit: whitened residuals r = (simulated − logged) / σ per channel (positions, and pressures when
logged), cost ½ rᵀr, minimised by Levenberg-Marquardt (``tuning.solvers.lm``) on the exact
forward-mode Jacobian (normal equations in blocks: each window's corrections are eliminated by a
Schur complement, so no dense Jacobian of all windows is formed), or by L-BFGS (``optimiser =
"lbfgs"``: ``tuning.solvers.lbfgs``, the one tune uses) in Gauss-Newton-preconditioned
coordinates (slower: dozens of iterations where LM needs ~10); each fit says why it stopped
(``fit['stopped']``, a ``tuning.solvers.Stopped`` per fit). σ
starts at the model's encoder noise (positions) and ``sigma_P`` (pressures); after a first fit
each channel's σ is set to its RMS residual, never below that sensor noise, and the fit is
repeated (iteratively reweighted).
The windows are evaluated in compiled chunks of ``CHUNK``, so logs of any length reuse one program.

Intervals: Gauss-Newton / Fisher information F = JᵀJ of the whitened residuals at the estimate
(J by forward mode), the start corrections marginalised (the θ block of F⁻¹ = inverse of the
Schur complement); eigenvalues below 1e-12·max count as no information (infinite variance for
every parameter with weight on them). Residuals with model error are correlated over tens to
hundreds of samples, so F⁻¹ overstates the data; the covariance reported is the sandwich
S⁻¹ Ω S⁻¹ with Ω the Newey-West long-run covariance of the per-period scores (windows
independent), never below the Gauss-Newton variance (``tuning.ident_stats.robust_covariance``),
times κ² (``CALIBRATION``, measured on synthetic hidden plants: model error biases the estimates
beyond what the residuals show). 95 % interval on θ: θ̂ ± 1.96 σ_θ, mapped to values
(asymmetric). A parameter whose interval spans more than a factor ``flag_factor`` on either
side, or whose nominal is 0 (no factor can move it), or that the plant options switch off, is
reported ``determined = False``: the estimate stays near the nominal, but it is not claimed.

Model error is reported, not hidden (``fit``): σ per channel after the fit (the weights of the
reweighted fit) beside the sensor noise it started from (their ratio is the model error), the
whiteness test of each channel's residuals, and the pairs correlated beyond 0.9 with the
combination the data determine.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.types import Model, PlantOptions
from tuning import grad, ident_stats, profile
from tuning.ident_stats import Z95
from tuning.ident_fit import (CHUNK, Blocks, _apply_precond, _chunked, _grad_chunk, _inv_sqrt,  # noqa: F401
                              _levenberg_marquardt, lbfgs_fit,
                              _blk_chunk, _pinv_psd, _precond_cost, _res_chunk, _scores_chunk, _window_jacobians,
                              _with_diagonal, blocks, lm_step, reduced, sum_squares, time_scores)
from tuning.ident_model import (DEFAULT_NAMES, H_SCALE, NC, P_SCALE, PARAMS, Q_SCALE, V_SCALE, Problem,  # noqa: F401
                                Unknown, Windows, _param_entry, all_residuals, apply, corrections, local_fit,
                                make_windows, replay, start_state, unknowns, window_residual)

# κ, the calibration of the intervals: their half-widths (in log-factor) are κ times the robust
# ones (Newey-West sandwich, profile likelihood). Model error, what the replay misses of the
# plant, biases the estimates beyond what the residuals' statistics can show, so the robust
# intervals alone (the union of profile and Wald for the non-smooth parameters) held the truth for
# 94 of 176 determined parameters of seven hidden nonlinear plants, with κ from the other plants
# (leave one out) 119 of 126. Measured by ``python -m experiments.studies.close_loop --coverage-only --calibration 1``
# (seed 2024, the study's plants and 8 s designed experiment): the 95 % quantile, over the
# determined parameters of the hidden plants, of the factor each interval needed to hold its
# truth (for a Wald interval |z| / 1.96); the study's results.json holds what it is computed from
CALIBRATION = 3.64


@dataclasses.dataclass(frozen=True)
class IdentConfig:
    """window: periods per shooting window; sg_half: rows each side of the local fit for the
    window-start velocity; sigma_P: [Pa] pressure sensor noise (the first fit's weight, and the floor of the σ estimated); iterations: optimiser
    iterations per fit; optimiser: 'lm' (Levenberg-Marquardt on the block normal equations) or
    'lbfgs' (``tuning.solvers.lbfgs``, Gauss-Newton preconditioned); reweight: fits after the first (σ
    re-estimated before each); prior_log_std: σ of a weak Gaussian prior on each log-factor
    (LM only; keeps parameters the logs barely inform near their nominal values, negligible for
    determined ones; the reported intervals are from the data alone); bound: |θ| limit
    (log-factor); flag_factor: an interval wider than this factor on a side, or an estimate
    within 10 % of the bound, counts as undetermined; max_windows: fit at most this many windows,
    evenly spaced over the logs (0: all). The default, 16 windows of 0.5 s, is an 8 s designed
    experiment whole, and a longer log in the same minutes with wider intervals: each window costs
    its forward-mode Jacobian in every iteration and profile point;
    warm_windows: the first fit (LM, with reweight ≥ 1) on at most this many windows, evenly spaced
    (0: all): most of the iterations then cost a fraction, and the fits on all windows start near
    the optimum (the estimates and intervals are those of the last fit, on all windows); profile:
    profile-likelihood intervals for the determined non-smooth parameters (``tuning.profile``:
    dead zone, threshold, hysteresis, F_c), ``profile_refits`` chord steps per point, the interval
    reported the union of the profile and the Wald one; off by default: on the hidden plants of the
    close-loop study (seeds 2024 and 3031) no profile interval reached beyond its Wald one, so the union
    was the Wald interval, at a third of identify's time; chord_steps:
    LM only, after each accepted step at most this many more with the same normal-equation
    blocks and the exact gradient at the new point (reverse mode: a few replays against the
    Jacobian's p + 4n tangents), while each lowers the cost by a quarter of the one before;
    calibration: κ ≥ 1, the intervals' half-widths in log-factor are κ times the robust ones
    (``CALIBRATION``; 1: uncalibrated), the covariance κ² times, the determined rule applied to them."""

    window: int = 500
    sg_half: int = 20
    sigma_P: float = 1e4
    iterations: int = 30
    optimiser: str = "lm"
    prior_log_std: float = 1.0
    reweight: int = 1
    bound: float = math.log(20.0)
    flag_factor: float = 2.0
    max_windows: int = 16
    warm_windows: int = 4
    profile: bool = False
    profile_refits: int = 2
    chord_steps: int = 3
    calibration: float = CALIBRATION



class Result(NamedTuple):
    """theta: (p,) log-factors (value = nominal · exp(θ)); std: (p,) standard deviation of θ
    (start corrections marginalised; inf: not determined); unknowns; skipped (label -> reason);
    table: list of per-parameter dicts (the results.json entries); fit: dict of residual
    statistics; sigma_q, sigma_P: (n,) post-fit residual scales; windows, D: the shooting
    windows and their start corrections; cov: (p, p) covariance of θ behind ``std`` (its diagonal
    raised to the Gauss-Newton variance where that is larger; rows of undetermined θ not meaningful)."""

    theta: np.ndarray
    std: np.ndarray
    unknowns: list
    skipped: dict
    table: list
    fit: dict
    sigma_q: np.ndarray
    sigma_P: np.ndarray | None
    windows: Windows
    D: np.ndarray
    cov: np.ndarray | None = None



def identify(model: Model, opts: PlantOptions, logs, *, names=DEFAULT_NAMES, cfg: IdentConfig = IdentConfig(),
             progress=None) -> Result:
    """Estimate the unknowns of ``names`` from ``logs`` (list of ``RunLog``) with the plant of
    ``model`` (nominal values) and ``opts``. Module doc for the method. All logs must share the
    sampling period and the joint count of the model. progress: callable taking a line, called
    after each iteration (iteration, cost, seconds per iteration, estimated time of the fit).

    A numerical failure (a replay that is not finite at the nominal values, a linear algebra that
    does not converge) is a ValueError saying what was being solved."""
    try:
        return _identify(model, opts, logs, names, cfg, progress)
    except np.linalg.LinAlgError as err:
        raise ValueError(f"identify: the least-squares fit failed while solving the Gauss-Newton normal equations of "
                         f"the parameters ({err}); the logs may not excite them, or hold values far from this plant: "
                         f"fit fewer parameters, or check the logs' units and the config's [arm] and [plant]") from None


def _identify(model, opts, logs, names, cfg, progress) -> Result:
    n = model.n
    for lg in logs:
        if lg.n != n:
            raise ValueError(f"{lg.source}: the log has {lg.n} joints, the arm {n}")
    L = logs[0].L
    for lg in logs[1:]:
        if abs(lg.L - L) > 1e-9 * L:
            raise ValueError(f"{lg.source}: sampling period {lg.L:g} s differs from {logs[0].source}'s {L:g} s")
    unk, skipped = unknowns(model, names, opts)
    if not unk:
        raise ValueError("identify: nothing to identify (" + "; ".join(f"{k}: {v}" for k, v in skipped.items()) + ")")
    has_P = all(lg.P_L is not None for lg in logs)
    w = make_windows(logs, cfg.window, cfg.sg_half, max_windows=cfg.max_windows)
    dtype = w.q.dtype
    B = w.q.shape[0]
    p = len(unk)
    k = NC * n
    unk = tuple(unk)
    pb = Problem(model, unk, opts, L, has_P, cfg.bound)
    static = (unk, opts, L, has_P, cfg.bound)
    sig_q = jnp.maximum(jnp.asarray(model.nl.encoder_noise, dtype), 1e-7)
    sig_P = jnp.full((n,), cfg.sigma_P, dtype)
    sig_q0, sig_P0 = sig_q, sig_P  # the sensors' noise: what the residuals would be without model error
    clamp = lambda phi: cfg.bound * jnp.tanh(phi / cfg.bound)  # noqa: E731 (|θ| < bound, smooth)

    res_jit = lambda phi, D, sq, sp: _chunked(_res_chunk, static, model, phi, D, w, sq, sp)  # noqa: E731
    bs_jit = lambda phi, D, sq, sp: _chunked(_blk_chunk, static, model, phi, D, w, sq, sp)  # noqa: E731
    blk_jit = lambda phi, D, sq, sp: bs_jit(phi, D, sq, sp)[0]  # noqa: E731
    grd_jit = lambda phi, D, sq, sp: _chunked(_grad_chunk, static, model, phi, D, w, sq, sp)  # noqa: E731

    def rms(r, sq, sp):
        """Per-joint RMS of unwhitened residuals: positions [rad or m], pressures [Pa] or None."""
        Wn = w.q.shape[1] * n
        rr = np.asarray(r)
        out_q = np.sqrt(np.mean(rr[:, :Wn].reshape(-1, n) ** 2, 0)) * np.asarray(sq)
        out_P = np.sqrt(np.mean(rr[:, Wn:].reshape(-1, n) ** 2, 0)) * np.asarray(sp) if has_P else None
        return out_q, out_P

    tau_of = lambda r: correlation_time(r, w.q.shape[1], n)  # noqa: E731
    phi = jnp.zeros(p, dtype)
    D = jnp.zeros((B, k), dtype)
    t0 = time.perf_counter()
    before_q, before_P = rms(res_jit(phi, D, sig_q, sig_P), sig_q, sig_P)
    if not (np.all(np.isfinite(before_q)) and (before_P is None or np.all(np.isfinite(before_P)))):
        raise ValueError("identify: the replay of the logged currents at the nominal parameters is not finite (the "
                         "plant diverges within a window): shorten --window, or check the logs against the config's "
                         "[arm] and [plant]")
    if progress:
        progress(f"replay of {B} windows compiled and run: {time.perf_counter() - t0:.1f} s")
    history, stops = [], []  # per fit: its costs, why it stopped (tuning.solvers.Stopped)
    if cfg.optimiser == "lbfgs":
        # one compiled value+gradient for every fit (its start point, preconditioner and σ arguments)
        pre_vg, pre_traces = grad.value_and_grad(
            lambda z, x0, P, sq, sp: (lambda c: (c, {"diverged": ~jnp.isfinite(c)}))(
                _precond_cost(pb, w, clamp, p, B, k, x0, P, z, sq, sp)))
    sub = None  # the warm start: the first fit on a few evenly spaced windows (the same compiled chunks)
    if cfg.optimiser == "lm" and cfg.reweight > 0 and 0 < cfg.warm_windows < B:
        sub = np.unique(np.round(np.linspace(0, B - 1, cfg.warm_windows)).astype(int))
    for r in range(1 + cfg.reweight):
        say = None if progress is None else (lambda line, r=r: progress(
            f"fit {r + 1}/{1 + cfg.reweight}" + (f" (warm start, {len(sub)} of {B} windows)" if r == 0 and sub is not None
                                                  else "") + f": {line}"))
        if cfg.optimiser == "lm" and r == 0 and sub is not None:
            ws = jax.tree.map(lambda x: x[sub], w)
            res_s = lambda ph, DD, sq, sp: _chunked(_res_chunk, static, model, ph, DD, ws, sq, sp)  # noqa: E731
            blk_s = lambda ph, DD, sq, sp: _chunked(_blk_chunk, static, model, ph, DD, ws, sq, sp)[0]  # noqa: E731
            grd_s = lambda ph, DD, sq, sp: _chunked(_grad_chunk, static, model, ph, DD, ws, sq, sp)  # noqa: E731
            phi, D_s, hist, why = _levenberg_marquardt(res_s, blk_s, clamp, phi, D[sub], sig_q, sig_P, cfg.iterations,
                                                  1.0 / cfg.prior_log_std**2, progress=say, tau_of=tau_of,
                                                  grad_jit=grd_s, chord=cfg.chord_steps)
            D = D.at[sub].set(D_s)
        elif cfg.optimiser == "lm":
            phi, D, hist, why = _levenberg_marquardt(res_jit, blk_jit, clamp, phi, D, sig_q, sig_P, cfg.iterations,
                                                1.0 / cfg.prior_log_std**2, progress=say, tau_of=tau_of,
                                                grad_jit=grd_jit, chord=cfg.chord_steps)
        else:  # L-BFGS (tuning.solvers.lbfgs) in coordinates that make the Gauss-Newton metric block-wise the identity
            bl = blk_jit(clamp(phi), D, sig_q, sig_P)
            S, _, _ = reduced(bl)
            P = (jnp.asarray(_inv_sqrt(S), dtype), jnp.asarray(_inv_sqrt(np.asarray(bl.E)), dtype))
            x0 = jnp.concatenate([phi, D.reshape(-1)])
            t1 = time.perf_counter()
            z, hist, why = lbfgs_fit((lambda z, x0=x0, P=P, sq=sig_q, sp=sig_P: pre_vg(z, x0, P, sq, sp), pre_traces),
                                     jnp.zeros_like(x0), cfg.iterations)
            if say:
                dt = time.perf_counter() - t1
                say(f"{len(hist) - 1} L-BFGS iterations, cost {hist[-1]:.6g}, {dt:.1f} s "
                    f"({dt / max(len(hist) - 1, 1):.2f} s/iteration)")
            x = x0 + _apply_precond(P, z, p, B, k)
            phi, D = x[:p], x[p:].reshape(B, k)
        history.append(hist)
        stops.append(str(why))
        if r == 0 and sub is not None:  # σ from the windows fitted (the others' start corrections are not yet)
            new_q, new_P = rms(res_s(clamp(phi), D[sub], sig_q, sig_P), sig_q, sig_P)
        else:
            new_q, new_P = rms(res_jit(clamp(phi), D, sig_q, sig_P), sig_q, sig_P)
        # each channel weighted by its own noise level, never below the sensor's: a channel that did
        # not move in the windows fitted (a quantised encoder at rest replays exactly) has a zero
        # residual there, and a σ of zero would weight its motion elsewhere without bound
        sig_q = jnp.asarray(np.maximum(new_q, np.asarray(sig_q0)), dtype)
        if has_P:
            sig_P = jnp.asarray(np.maximum(new_P, np.asarray(sig_P0)), dtype)
    theta = clamp(phi)
    # Gauss-Newton / Fisher information at the estimate with the residual scales of the fit;
    # the window start corrections marginalised (Schur complement); then the covariance robust
    # to correlated residuals (tuning.ident_stats)
    bl, scores = bs_jit(theta, D, sig_q, sig_P)  # scores: (B, W, p), from the same Jacobians
    m_res = int(np.prod(w.q.shape)) * (2 if has_P else 1)
    k_eff = (NC if opts.hysteresis else NC - 1) * n  # the play memory is no unknown without hysteresis
    dof = max(m_res - p - B * k_eff, 1)
    s2 = float(np.sum(np.asarray(bl.rr))) / dof  # residual variance of the whitened fit (≈ 1 by the reweighting)
    S, _, _ = reduced(bl)
    S_pinv, keep, V = ident_stats.pinv_psd(S)
    var_gn = np.diag(S_pinv) * s2
    # a parameter with weight on a direction of no information has no finite variance
    null_w = np.sqrt(np.sum(V[:, ~keep] ** 2, axis=1)) if (~keep).any() else np.zeros(p)
    finite = null_w <= 1e-6
    r_all = np.asarray(res_jit(theta, D, sig_q, sig_P))  # (B, W·n·c) whitened
    Wp = w.q.shape[1]
    jn = model.body.joint_names
    white = {f"q[{jn[j]}]": ident_stats.whiteness(r_all[:, :Wp * n].reshape(B, Wp, n)[:, :, j]) for j in range(n)}
    if has_P:
        white |= {f"P_L[{jn[j]}]": ident_stats.whiteness(r_all[:, Wp * n:].reshape(B, Wp, n)[:, :, j])
                  for j in range(n)}
    tau = max(v["correlation_time_samples"] for v in white.values())
    scores = np.asarray(scores)
    cov, var, method = ident_stats.robust_covariance(S_pinv, s2, scores, tau=tau, rank=int(keep.sum()))
    var = var * cfg.calibration**2  # the calibrated variances (CALIBRATION): intervals, profile scale, posterior
    cov = _with_diagonal(cov, var)  # the correlations of the Newey-West estimate, the variances reported
    std = np.where(finite, np.sqrt(np.maximum(var, 0.0)), np.inf)
    after_q, after_P = rms(res_jit(theta, D, jnp.ones(n, dtype), jnp.ones(n, dtype)), np.ones(n), np.ones(n))
    th = np.asarray(theta)
    dC = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(dC, dC)
    labels = [u.label for u in unk]
    sloppy = ident_stats.sloppy_pairs(cov, th, labels, nominals=[u.nominal for u in unk], finite=finite)
    table = []
    for i, u in enumerate(unk):
        if np.isfinite(std[i]):
            lo = u.nominal * math.exp(max(min(th[i] - Z95 * std[i], 700), -700))
            hi = u.nominal * math.exp(max(min(th[i] + Z95 * std[i], 700), -700))
        else:
            lo, hi = 0.0, math.inf
        at_bound = abs(th[i]) > 0.9 * cfg.bound
        determined = bool(np.isfinite(std[i]) and Z95 * std[i] <= math.log(cfg.flag_factor) and not at_bound)
        others = [(abs(float(corr[i, j])), unk[j].label) for j in range(p) if j != i]
        strongest = max(others, default=(float("nan"), None))
        table.append({"name": u.label, "parameter": u.name, "joint": u.joint, "nominal": u.nominal,
                      "estimate": u.nominal * math.exp(th[i]), "factor": math.exp(th[i]),
                      "ci95": [lo, hi], "std_log": float(std[i]),
                      "std_log_gauss_newton": float(math.sqrt(var_gn[i])) if finite[i] else math.inf,
                      "determined": determined, "at_bound": bool(at_bound),
                      "sloppy_with": [q["pair"][1 - q["pair"].index(u.label)] for q in sloppy if u.label in q["pair"]],
                      "most_correlated": {"with": strongest[1], "abs_corr": strongest[0]}})
    # the non-smooth parameters: profile-likelihood intervals in place of the Wald ones (tuning.profile)
    which = [i for i, u in enumerate(unk) if cfg.profile and u.name in profile.PROFILED and table[i]["determined"]]
    t_prof = time.perf_counter()
    profile.profile_rows(
        table, which, lambda t, DD: 0.5 * sum_squares(np.asarray(res_jit(jnp.asarray(t, dtype), jnp.asarray(DD, dtype),
                                                                           sig_q, sig_P))),
        grad=lambda t, DD: tuple(np.asarray(x) for x in grd_jit(jnp.asarray(t, dtype), jnp.asarray(DD, dtype),
                                                                sig_q, sig_P)[:2]),
        bl=bl, reduced_fn=reduced, theta=th, D=np.asarray(D), var=var, S_pinv=S_pinv,
        prior=profile.log_prior(1.0 / cfg.prior_log_std**2, cfg.bound), flag_factor=cfg.flag_factor,
        refits=cfg.profile_refits, progress=progress)
    t_prof = time.perf_counter() - t_prof
    fit = {"windows": B, "periods_per_window": cfg.window, "L_s": L, "residuals": m_res,
           "unknowns": p, "start_corrections": B * k_eff, "pressures_logged": has_P, "optimiser": cfg.optimiser,
           "iterations": [len(h) - 1 for h in history], "cost": [h[-1] if h else None for h in history],
           # the last fit stopped by its convergence test (or found no descent), not by the iteration cap
           "converged": bool(len(history[-1]) - 1 < cfg.iterations), "stopped": stops,
           "residual_variance_whitened": s2,
           # σ is re-estimated from the residuals (the fit's weights); the sensor noise is what they
           # would be without model error: a ratio far above 1 is model error, not noise
           "sigma_q_sensor": np.asarray(sig_q0).tolist(), "sigma_q_estimated": np.asarray(sig_q).tolist(),
           "model_error_ratio_q": (np.asarray(sig_q) / np.asarray(sig_q0)).tolist(),
           "sigma_P_sensor_Pa": np.asarray(sig_P0).tolist() if has_P else None,
           "sigma_P_estimated_Pa": np.asarray(sig_P).tolist() if has_P else None,
           "model_error_ratio_P": (np.asarray(sig_P) / np.asarray(sig_P0)).tolist() if has_P else None,
           "whiteness": white, "residuals_white": all(v["white"] for v in white.values()),
           "correlation_time_samples": tau, "covariance": method, "calibration": cfg.calibration,
           "sloppy_pairs": sloppy,
           "rms_q_before": before_q.tolist(), "rms_q_after": after_q.tolist(),
           "rms_P_before_Pa": None if before_P is None else before_P.tolist(),
           "rms_P_after_Pa": None if after_P is None else after_P.tolist(),
           "information_rank": int(keep.sum()), "profiled": [unk[i].label for i in which],
           "profile_seconds": t_prof}
    return Result(theta=th, std=std, unknowns=unk, skipped=skipped, table=table, fit=fit,
                  sigma_q=np.asarray(sig_q), sigma_P=np.asarray(sig_P) if has_P else None, windows=w,
                  D=np.asarray(D), cov=cov)


def correlation_time(r, W: int, n: int) -> float:
    """[samples] the longest residual correlation time over the channels
    (``ident_stats.correlation_time``) of whitened residuals r (B, W·n·c) in the layout of
    ``window_residual`` (channel, period, joint)."""
    r = np.asarray(r)
    x = r.reshape(r.shape[0], -1, W, n)
    return max(ident_stats.correlation_time(ident_stats.autocorrelation(x[:, c, :, j], ident_stats.MAX_LAG))
               for c in range(x.shape[1]) for j in range(n))


def expected_intervals(model: Model, opts: PlantOptions, logs, *, names=DEFAULT_NAMES, cfg: IdentConfig = IdentConfig(),
                       sigma_P: float | None = None) -> dict:
    """What a log would determine, before it is fitted: the Gauss-Newton information of ``logs``
    (list of ``RunLog``, e.g. a noiseless simulation of a designed experiment) at the nominal
    values of ``model``, white residuals at the sensor noise (positions: the model's encoder
    noise; pressures: ``sigma_P`` [Pa], default ``cfg.sigma_P``), start corrections marginalised.
    So the intervals are the best the experiment can give: model error widens them
    (``identify`` reports both). Returns {"unknowns": [Unknown], "skipped": {label: why},
    "std_log": (p,) (inf: no information), "ci95": [[lo, hi]] values, "determined": [bool]
    (the rule of ``identify``), "windows": B}."""
    n = model.n
    unk, skipped = unknowns(model, names, opts)
    if not unk:
        raise ValueError("identify: nothing to identify (" + "; ".join(f"{k}: {v}" for k, v in skipped.items()) + ")")
    unk = tuple(unk)
    has_P = all(lg.P_L is not None for lg in logs)
    w = make_windows(logs, cfg.window, cfg.sg_half, max_windows=cfg.max_windows)
    dtype = w.q.dtype
    B, p = w.q.shape[0], len(unk)
    static = (unk, opts, logs[0].L, has_P, cfg.bound)
    sig_q = jnp.maximum(jnp.asarray(model.nl.encoder_noise, dtype), 1e-7)
    sig_P = jnp.full((n,), cfg.sigma_P if sigma_P is None else sigma_P, dtype)
    bl = _chunked(_blk_chunk, static, model, jnp.zeros(p, dtype), jnp.zeros((B, NC * n), dtype), w, sig_q, sig_P)[0]
    S, _, _ = reduced(bl)
    S_pinv, keep, V = ident_stats.pinv_psd(S)
    null_w = np.sqrt(np.sum(V[:, ~keep] ** 2, axis=1)) if (~keep).any() else np.zeros(p)
    std = np.where(null_w <= 1e-6, np.sqrt(np.maximum(np.diag(S_pinv), 0.0)), np.inf)
    ci = [[u.nominal * math.exp(-min(Z95 * s, 700)), u.nominal * math.exp(min(Z95 * s, 700))] if np.isfinite(s)
          else [0.0, math.inf] for u, s in zip(unk, std)]
    det = [bool(np.isfinite(s) and Z95 * s <= math.log(cfg.flag_factor)) for s in std]
    return {"unknowns": list(unk), "skipped": skipped, "std_log": std, "ci95": ci, "determined": det, "windows": B}



def simulated(model: Model, opts: PlantOptions, result_or_none, *, logs_windows: Windows, L: float, has_P: bool):
    """Replayed positions (B, W, n) of the windows: nominal (result None, no start corrections)
    or at the estimate with its start corrections (for the before/after figure)."""
    n = model.n
    if result_or_none is None:
        unk, theta, D = [], jnp.zeros(0), jnp.zeros((logs_windows.q.shape[0], NC * n))
    else:
        unk, theta, D = result_or_none.unknowns, jnp.asarray(result_or_none.theta), jnp.asarray(result_or_none.D)
    def one(d, w1):
        m = apply(model, unk, theta, bound=None)
        s, h = start_state(m, opts, w1.q0, w1.v0, w1.a0, w1.P0, w1.u_prev, has_P, *corrections(d))
        return replay(m, opts, L, state=s, hys=h, u=w1.u)[0]

    return np.asarray(jax.jit(jax.vmap(one))(D, logs_windows))


def identified_model(model: Model, result: Result) -> Model:
    """The model with the estimates in place of the nominal values."""
    return apply(model, result.unknowns, jnp.asarray(result.theta))


def excitation(q0, K: int, L: float, *, amplitude, freqs=(0.23, 0.51, 0.97), seed: int = 0):
    """(K+1, n) joint references for an identification run: q0 plus a sum of sines per joint
    (random phases, ``amplitude`` (n,) [rad or m] per sine), starting smoothly from rest (the
    sines are faded in over the first second with a quintic ramp)."""
    rng = np.random.default_rng(seed)
    q0 = np.asarray(q0, float)
    n = q0.shape[0]
    t = np.arange(K + 1) * L
    s = np.clip(t / 1.0, 0, 1)
    fade = 10 * s**3 - 15 * s**4 + 6 * s**5
    x = np.zeros((K + 1, n))
    for f in freqs:
        ph = rng.uniform(0, 2 * np.pi, n)
        x += np.sin(2 * np.pi * f * t[:, None] + ph) - np.sin(ph)
    return q0 + fade[:, None] * x * np.asarray(amplitude, float)
