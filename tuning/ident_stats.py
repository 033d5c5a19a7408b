"""Honest error bars for ``tuning.identify``: a covariance robust to correlated residuals, a
whiteness test of the residuals, and the combinations that sloppy parameter pairs determine.

All host-side numpy on the normal-equation blocks the fit has already formed (no new Jacobian).

Covariance (``robust_covariance``): the residuals of a replay with model error are far from
white (lag-1 autocorrelation 0.7-0.99 measured on nonlinear plants), so the Gauss-Newton
information JᵀJ overstates the data by about the correlation time. The estimate θ̂ solves
Σ_t s_t(θ̂) = 0 over the per-period scores s_t (start corrections profiled out), so its
covariance is the sandwich S⁺ Ω S⁺ with Ω the long-run covariance of the scores: Newey-West
(Bartlett kernel, Newey & West 1987) within each window, with a bandwidth of a few residual
correlation times, the windows independent (each starts from its own logged state, with its own
start corrections). With many windows the cluster-robust window sandwich (Liang & Zeger 1986;
Cameron & Miller 2015, *A practitioner's guide to cluster-robust inference*)

    Cov(θ) = B/(B−1) · S⁺ (Σ_b ĝ_b ĝ_bᵀ) S⁺,   ĝ_b = g_b − C_b E_b⁺ h_b − mean,

is a second estimate that needs no bandwidth; each parameter's variance is the largest of
these and the Gauss-Newton one.
"""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054  # the standard normal's two-sided 95 % quantile
MIN_WINDOWS_PER_PARAM = 2.0  # below B = 2p the window sandwich is too noisy to use (rank ≤ B − 1)
SLOPPY = 0.9  # |correlation| above this: the pair is reported as the combination the data determine
MAX_LAG = 200  # [samples] longest lag of the autocorrelation (the correlation times measured: 17-200)
LB_LAGS = 20  # lags of the Ljung-Box whiteness statistic


def pinv_psd(S, rtol: float = 1e-12):
    """(S⁺ (p, p), keep (p,) bool, V (p, p)): pseudo-inverse of symmetric PSD S by eigen-decomposition;
    keep marks the eigen-directions with information (λ > rtol·λ_max)."""
    lam, V = np.linalg.eigh(S)
    keep = lam > rtol * max(lam.max(), 1e-300)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    return (V * inv) @ V.T, keep, V


def window_scores(g, C, Ei, *, h):
    """(B, p) per-window score of θ with the window's start corrections profiled out:
    g (B, p) J_θᵀr, C (B, p, k) J_θᵀJ_δ, Ei (B, k, k) (J_δᵀJ_δ)⁺, h (B, k) J_δᵀr."""
    return np.asarray(g) - np.einsum("bpk,bkl,bl->bp", np.asarray(C), np.asarray(Ei), np.asarray(h))


def window_sandwich(S_pinv, scores):
    """(p, p) cluster-robust covariance B/(B−1) · S⁺ M S⁺ with M = Σ_b (ĝ_b − ḡ)(ĝ_b − ḡ)ᵀ over the
    B windows' scores (B, p) (module doc). Units: those of S⁻¹ (θ is a log-factor: dimensionless)."""
    s = np.asarray(scores)
    B = s.shape[0]
    s = s - s.mean(0)
    M = s.T @ s
    return B / max(B - 1, 1) * S_pinv @ M @ S_pinv


def autocorrelation(x, max_lag: int):
    """(max_lag + 1,) autocorrelation of the residual series x (B, W): each window's series
    demeaned on its own, the lag products summed over windows (no product across a window boundary)."""
    x = np.asarray(x, float)
    x = x - x.mean(1, keepdims=True)
    W = x.shape[1]
    max_lag = max(0, min(max_lag, W - 1))
    c0 = float(np.sum(x * x))
    if c0 <= 0:
        return np.r_[1.0, np.zeros(max_lag)]
    return np.array([1.0] + [float(np.sum(x[:, lag:] * x[:, :-lag])) / c0 for lag in range(1, max_lag + 1)])


def correlation_time(rho) -> float:
    """[samples] integrated autocorrelation time τ = 1 + 2 Σ_k ρ_k, the sum stopped at the first
    non-positive ρ_k (the initial positive sequence; Geyer 1992): the factor by which correlated
    samples count less than white ones. τ = 1 for white residuals, ≥ 1 always."""
    rho = np.asarray(rho)[1:]
    stop = np.argmax(rho <= 0) if np.any(rho <= 0) else rho.shape[0]
    return float(max(1.0, 1.0 + 2.0 * np.sum(rho[:stop])))


def chi2_quantile(q: float, k: int) -> float:
    """Wilson-Hilferty approximation of the q-quantile of χ² with k degrees of freedom
    (good to ~1 % for k ≥ 5): k (1 − 2/(9k) + z √(2/(9k)))³."""
    z = math.sqrt(2.0) * _erfinv(2.0 * q - 1.0)
    a = 2.0 / (9.0 * k)
    return k * (1.0 - a + z * math.sqrt(a)) ** 3


def _erfinv(y: float) -> float:
    # Newton on math.erf from Winitzki's approximation (enough for a test threshold)
    a = 0.147
    ln = math.log(1.0 - y * y)
    x = math.copysign(math.sqrt(math.sqrt((2 / (math.pi * a) + ln / 2) ** 2 - ln / a) - (2 / (math.pi * a) + ln / 2)), y)
    for _ in range(3):
        x -= (math.erf(x) - y) / (2 / math.sqrt(math.pi) * math.exp(-x * x))
    return x


def whiteness(x, lags: int = LB_LAGS, max_lag: int = MAX_LAG) -> dict:
    """Whiteness test of one channel's residuals x (B, W) (windows × samples): lag-1
    autocorrelation, integrated correlation time [samples] (``correlation_time``), and the
    Ljung-Box statistic Q = N(N+2) Σ_{k≤lags} ρ_k²/(N−k) (N = B·W) against its χ²(lags) 95 %
    quantile: white = Q below it."""
    x = np.asarray(x, float)
    rho = autocorrelation(x, max(max_lag, lags))
    N = x.size
    ks = np.arange(1, min(lags, rho.shape[0] - 1) + 1)
    Q = float(N * (N + 2) * np.sum(rho[ks] ** 2 / (N - ks))) if ks.size else 0.0
    crit = chi2_quantile(0.95, max(int(ks.size), 1))
    return {"lag1_autocorrelation": float(rho[1]) if rho.shape[0] > 1 else 0.0,
            "correlation_time_samples": correlation_time(rho), "ljung_box_Q": Q, "ljung_box_lags": int(ks.size),
            "chi2_95": crit, "white": bool(Q < crit)}


def sloppy_pairs(cov, theta, labels, *, nominals, finite, threshold: float = SLOPPY) -> list:
    """Pairs of parameters whose estimates correlate beyond ``threshold`` (|corr|), each with the
    combination the data do determine: the eigen-direction (a, b) of the pair's 2×2 covariance
    with the smaller variance, i.e. the product value_i^a · value_j^b (a, b scaled so that
    the larger in magnitude is +1), its estimate relative to the nominal product, the 95 % factor of that
    product, and the 95 % factor along the undetermined direction. cov (p, p) of the log-factors
    theta (p,); finite (p,) bool: parameters with a finite variance."""

    cov = np.asarray(cov)
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    out = []
    p = cov.shape[0]
    for i in range(p):
        for j in range(i + 1, p):
            if not (finite[i] and finite[j]) or abs(corr[i, j]) <= threshold:
                continue
            c2 = cov[np.ix_([i, j], [i, j])]
            lam, V = np.linalg.eigh(c2)
            good, bad = V[:, 0], V[:, 1]
            good = good / good[np.argmax(np.abs(good))]  # the larger exponent +1
            s_good = math.sqrt(max(float(good @ c2 @ good), 0.0))
            s_bad = math.sqrt(max(float(lam[1]), 0.0))
            comb = float(good @ np.asarray(theta)[[i, j]])
            out.append({
                "pair": [labels[i], labels[j]], "corr": float(corr[i, j]),
                "determined": f"{labels[i]}^{good[0]:.3g} * {labels[j]}^{good[1]:.3g}",
                "exponents": [float(good[0]), float(good[1])],
                "factor_on_nominal": math.exp(comb),
                "value": float(nominals[i] ** good[0] * nominals[j] ** good[1] * math.exp(comb)),
                "ci95_factor": math.exp(Z95 * s_good),
                "undetermined_direction_ci95_factor": math.exp(min(Z95 * s_bad, 700.0)),
            })
    return out


def newey_west(scores, bandwidth: int):
    """(p, p) long-run covariance Σ_b Ω_b of per-period scores (B, W, p), windows independent, each
    window's Ω_b the Bartlett-kernel (Newey-West) estimate of bandwidth ℓ = ``bandwidth`` periods,
    computed as overlapping batch means (Meketon & Schmeiser 1984; equal to Bartlett up to edge
    terms): Ω_b = W / (W − ℓ + 1) · (1/ℓ) Σ_t b_t b_tᵀ, b_t the sum of ℓ consecutive scores; ℓ ≥ W
    gives the window's total score outer product (the cluster estimate, uncentred)."""
    s = np.asarray(scores, float)
    B, W, p = s.shape
    ell = int(max(1, min(bandwidth, W)))
    c = np.concatenate([np.zeros((B, 1, p)), np.cumsum(s, axis=1)], axis=1)
    b = c[:, ell:] - c[:, :-ell]  # (B, W − ℓ + 1, p)
    return W / (W - ell + 1) / ell * np.einsum("btp,btq->pq", b, b)


NW_BANDWIDTH = 4.0  # Newey-West bandwidth in residual correlation times (Bartlett's bias ~ τ/ℓ)


def robust_covariance(S_pinv, s2: float, scores, *, tau: float, rank: int):
    """(cov (p, p), var (p,), description): the covariance of θ robust to correlated residuals,
    from S⁺ (p, p) (inverse information of the whitened fit), the whitened residual variance s2,
    the per-period scores (B, W, p) (``tuning.identify.time_scores``), the residuals' correlation
    time τ [periods] and the information's rank. cov = S⁺ Ω S⁺ with Ω the Newey-West long-run
    covariance of the scores (bandwidth ⌈``NW_BANDWIDTH`` τ⌉, windows independent); var, its
    diagonal, raised to the Gauss-Newton s2·S⁺, to the window sandwich where there are at least
    ``MIN_WINDOWS_PER_PARAM`` windows per parameter, and to s2·τ·S⁺ where there are fewer
    independent batches (B·W/ℓ) than that (Ω then has too few terms to fill every direction)."""
    s = np.asarray(scores)
    B, W, _ = s.shape
    ell = int(min(W, math.ceil(NW_BANDWIDTH * tau)))
    cov = S_pinv @ newey_west(s, ell) @ S_pinv
    var = np.maximum(np.diag(cov), np.diag(S_pinv) * s2)
    parts = [f"Newey-West within windows (bandwidth {ell} periods = {NW_BANDWIDTH:g} x correlation time {tau:.3g}), "
             f"{B} windows independent; at least the Gauss-Newton variance"]
    if B >= MIN_WINDOWS_PER_PARAM * rank:
        sand = window_sandwich(S_pinv, s.sum(1))
        var = np.maximum(var, np.diag(sand))
        parts.append(f"and the window sandwich over {B} windows")
    batches = B * W / ell
    if batches < MIN_WINDOWS_PER_PARAM * rank:
        var = np.maximum(var, np.diag(S_pinv) * s2 * tau)
        parts.append(f"and the Gauss-Newton variance x correlation time ({batches:.0f} independent batches for "
                     f"{rank} parameters)")
    return cov, var, ", ".join(parts)
