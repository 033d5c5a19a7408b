"""The error bars of identification against closed forms and Monte Carlo (pure numpy, fast):
the window sandwich on a linear regression with AR(1) errors inside windows matches the spread
of the estimates over replicates where the Gauss-Newton variance does not; the correlation time
of AR(1) residuals is (1 + ρ) / (1 − ρ); the whiteness test tells white from correlated; the
sloppy pair reports the combination the data determine."""

import math

import numpy as np
import pytest

from tuning import ident_stats as st


def ar1(rng, shape, rho):
    """AR(1) series along the last axis, unit marginal variance."""
    e = rng.standard_normal(shape)
    x = np.empty(shape)
    x[..., 0] = e[..., 0]
    for k in range(1, shape[-1]):
        x[..., k] = rho * x[..., k - 1] + math.sqrt(1 - rho**2) * e[..., k]
    return x


def test_window_sandwich_matches_the_spread_of_estimates_with_correlated_residuals():
    rng = np.random.default_rng(0)
    B, W, p, rho, reps = 60, 200, 2, 0.95, 300
    t = np.linspace(0, 1, W)
    X = np.stack([np.sin(2 * np.pi * 1.5 * t), np.cos(2 * np.pi * 0.7 * t) + 0.3], -1)  # (W, p) same per window
    S = B * X.T @ X
    S_pinv, keep, _ = st.pinv_psd(S)
    assert keep.all()
    est, sand, gn = [], [], []
    for _ in range(reps):
        e = ar1(rng, (B, W), rho)  # (B, W) residual, unit variance
        g = np.einsum("wp,bw->bp", X, e)  # scores at the truth; the OLS estimate is S⁻¹ Σ g
        est.append(S_pinv @ g.sum(0))
        r = e - np.einsum("wp,p->w", X, est[-1])[None]
        scores = np.einsum("wp,bw->bp", X, r)
        sand.append(np.diag(st.window_sandwich(S_pinv, scores)))
        gn.append(np.diag(S_pinv) * np.mean(r**2))
    emp = np.var(np.asarray(est), axis=0)
    ratio_sand = np.mean(sand, 0) / emp
    ratio_gn = np.mean(gn, 0) / emp
    assert np.all(np.abs(ratio_sand - 1) < 0.25), ratio_sand
    assert np.all(ratio_gn < 0.2), ratio_gn  # the Gauss-Newton variance overstates the data several-fold


def test_correlation_time_of_ar1_is_its_closed_form():
    rng = np.random.default_rng(1)
    for rho in (0.0, 0.5, 0.8):
        x = ar1(rng, (40, 2000), rho)
        tau = st.correlation_time(st.autocorrelation(x, 200))
        assert tau == pytest.approx((1 + rho) / (1 - rho), rel=0.15, abs=0.15), rho


def test_whiteness_tells_white_from_correlated_residuals():
    rng = np.random.default_rng(2)
    white = [st.whiteness(rng.standard_normal((8, 500)))["white"] for _ in range(20)]
    assert sum(white) >= 16  # a 5 % test: about one in 20 fails by chance
    w = st.whiteness(ar1(rng, (8, 500), 0.7))
    assert not w["white"] and w["lag1_autocorrelation"] == pytest.approx(0.7, abs=0.05)


def test_chi2_quantile_against_tables():
    # chi-squared 95 % quantiles (Abramowitz & Stegun table 26.8)
    for k, q95 in ((5, 11.070), (10, 18.307), (20, 31.410), (40, 55.758)):
        assert st.chi2_quantile(0.95, k) == pytest.approx(q95, rel=0.01)


def test_sloppy_pair_reports_the_determined_combination():
    # θ1 + θ2 known to 1 %, θ1 − θ2 to 50 %: the product value1 · value2 is determined
    s_good, s_bad = 0.01, 0.5
    R = np.array([[1, 1], [1, -1]]) / math.sqrt(2)
    cov = R @ np.diag([s_good**2, s_bad**2]) @ R.T
    out = st.sloppy_pairs(cov, np.array([0.1, -0.05]), ["a", "b"], nominals=[2.0, 3.0], finite=np.array([True, True]))
    assert len(out) == 1
    q = out[0]
    assert q["pair"] == ["a", "b"] and q["corr"] < -0.99  # anti-correlated: their sum is known
    assert q["exponents"] == pytest.approx([1.0, 1.0], abs=1e-9)
    # std of θ1 + θ2 is √2 · s_good
    assert math.log(q["ci95_factor"]) == pytest.approx(1.959964 * math.sqrt(2) * s_good, rel=1e-6)
    assert q["value"] == pytest.approx(2.0 * 3.0 * math.exp(0.05), rel=1e-9)
    assert st.sloppy_pairs(np.diag([1.0, 1.0]), np.zeros(2), ["a", "b"], nominals=[1, 1], finite=np.array([True, True])) == []


def test_newey_west_is_the_long_run_variance_of_ar1_scores_and_the_cluster_sum_at_full_bandwidth():
    rng = np.random.default_rng(4)
    rho, B, W = 0.8, 200, 400
    s = ar1(rng, (B, W), rho)[..., None]  # (B, W, 1) unit variance
    lrv = st.newey_west(s, 4 * 9)[0, 0] / (B * W)  # τ = (1 + ρ)/(1 − ρ) = 9
    assert lrv == pytest.approx((1 + rho) / (1 - rho), rel=0.15)
    full = st.newey_west(s, W)
    np.testing.assert_allclose(full, np.einsum("bp,bq->pq", s.sum(1), s.sum(1)), rtol=1e-12)
    cov, var, how = st.robust_covariance(np.eye(1) / (B * W), 1.0, s, tau=9.0, rank=1)
    assert var[0] >= cov[0, 0] and "Newey-West" in how and "sandwich" in how
