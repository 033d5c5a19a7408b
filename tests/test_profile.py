"""Profile-likelihood intervals (tuning/profile.py) against closed forms, on least-squares problems
with the structure of identification: shared parameters θ and per-window start corrections.

- linear in every unknown: the profile interval is the Wald interval θ̂ ± 1.96 √Var exactly, for
  any reported variance (the calibration (S⁺)_ii / Var_i);
- one parameter entering through h(θ_i) = exp(θ_i), the rest linear: the profile deviance is
  q (h(θ_i) − ĥ)² (q the information of h on the scale of the reported variance), so the
  interval is log(ĥ ± 1.96 / √q), far from symmetric in θ_i;
- h(θ_i) = tanh(θ_i) near its saturation: the cost cannot rise enough on one side: open."""

import math

import numpy as np
import pytest

from tuning import profile as pf
from tuning.ident_fit import Blocks, reduced

B, M, P, K = 5, 40, 3, 2  # windows, rows per window, parameters, start corrections per window


def problem(h, seed=0, noise=0.3, t0=0.2):
    """Residual r_b = X_b[:, 1:] θ_rest + x_b h(θ_0) + Z_b d_b − y_b, its truth θ = (t0, 1, −1)."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((B, M, P))
    Z = rng.standard_normal((B, M, K))
    th_true = np.array([t0, 1.0, -1.0])
    lin = lambda t: np.einsum("bmp,p->bm", X[..., 1:], t[1:])  # noqa: E731
    y = np.einsum("bm,->bm", X[..., 0], float(h(th_true[:1])[0])) + lin(th_true) + rng.standard_normal((B, M)) * noise

    def resid(t, D):
        return X[..., 0] * h(t[:1])[0] + lin(t) + np.einsum("bmk,bk->bm", Z, D) - y

    def jac(t, D, eps=1e-7):
        J0 = X[..., 0] * (h(t[:1] + eps)[0] - h(t[:1] - eps)[0]) / (2 * eps)
        return np.concatenate([J0[..., None], X[..., 1:]], -1)

    def cost(t, D):
        return 0.5 * float(np.sum(resid(t, D) ** 2))

    def grad(t, D):
        r, J = resid(t, D), jac(t, D)
        return np.einsum("bmp,bm->bp", J, r), np.einsum("bmk,bm->bk", Z, r)

    return resid, jac, cost, grad, Z


def fit(resid, jac, Z, iters=50):
    """Gauss-Newton to the optimum; returns θ̂, D̂ and the blocks there."""
    t, D = np.zeros(P), np.zeros((B, K))
    for _ in range(iters):
        r, J = resid(t, D), jac(t, D)
        bl = Blocks(np.einsum("bmp,bmq->bpq", J, J), np.einsum("bmp,bmk->bpk", J, Z), np.einsum("bmk,bml->bkl", Z, Z),
                    np.einsum("bmp,bm->bp", J, r), np.einsum("bmk,bm->bk", Z, r), np.sum(r * r, 1))
        S, b, Ei = reduced(bl)
        dth = -np.linalg.solve(S, b)
        dD = -np.einsum("bkl,bl->bk", Ei, bl.h + np.einsum("bpk,p->bk", bl.C, dth))
        t, D = t + dth, D + dD
    return t, D, bl


def no_prior(t):
    return 0.0, np.zeros(P), np.zeros(P)


def interval(h, kappa=1.0, seed=0, noise=0.3, t0=0.2, **kw):
    resid, jac, cost, grad, Z = problem(h, seed, noise, t0)
    t, D, bl = fit(resid, jac, Z)
    S, _, Ei = reduced(bl)
    quad = pf.Quadratic(S, Ei, bl.C)
    Sp = np.linalg.inv(S)
    var = kappa * Sp[0, 0]
    out = pf.profile_interval(cost, grad, quad, prior=no_prior, theta=t, D=D, i=0, c_hat=cost(t, D), var_i=var,
                              s_pinv_ii=Sp[0, 0], **kw)
    # q / κ: the information of h(θ_0) with the other unknowns projected out, on the scale of Var
    q = 1.0 / (Sp[0, 0] * ((h(t[:1] + 1e-7)[0] - h(t[:1] - 1e-7)[0]) / 2e-7) ** 2) / kappa
    return t, var, q, out


@pytest.mark.parametrize("kappa", [1.0, 7.5])
def test_linear_model_profile_is_the_wald_interval(kappa):
    t, var, _, out = interval(lambda x: x, kappa)
    half = pf.CHI2_1_95**0.5 * math.sqrt(var)
    assert out["closed"]
    assert out["lo"] == pytest.approx(t[0] - half, rel=1e-6, abs=1e-9)
    assert out["hi"] == pytest.approx(t[0] + half, rel=1e-6, abs=1e-9)
    assert len(out["points"]) == 2  # linear: the first point per side, at the Wald bound, is the crossing


def test_exp_parameter_profile_matches_the_closed_form():
    t, _, q, out = interval(np.exp, kappa=12.0)
    h_hat, w = math.exp(t[0]), 1.959963984540054 / math.sqrt(q)
    assert w > 0.2 * h_hat  # a strongly asymmetric interval in θ_0
    assert out["closed"]
    assert out["lo"] == pytest.approx(math.log(h_hat - w), abs=2e-3)
    assert out["hi"] == pytest.approx(math.log(h_hat + w), abs=2e-3)
    wald = 1.959963984540054 * math.sqrt(1.0 / (q * h_hat**2))
    assert out["hi"] - t[0] < wald < t[0] - out["lo"]  # the profile, not the Wald interval


def test_saturating_parameter_is_reported_open():
    t, _, q, out = interval(np.tanh, kappa=7.5, t0=1.5, reach=4.0)
    assert math.tanh(t[0]) + 1.959963984540054 / math.sqrt(q) > 1.0  # the rise the upper side would need is beyond tanh's reach
    assert not out["closed"] and out["hi"] == math.inf and math.isfinite(out["lo"])


def test_a_diverged_replay_bounds_the_interval_without_failing():
    """A cost that is not finite beyond a value (a replay that diverges there, its gradients NaN):
    the side is closed at or inside that value, no linear algebra runs on NaN, and the other
    side is the linear model's Wald bound."""
    resid, jac, cost, grad, Z = problem(lambda x: x)
    t, D, bl = fit(resid, jac, Z)
    S, _, Ei = reduced(bl)
    Sp = np.linalg.inv(S)
    half = pf.CHI2_1_95**0.5 * math.sqrt(Sp[0, 0])
    edge = t[0] + 0.5 * half  # the cost rises by a quarter of the threshold there: diverged beyond

    def cost_d(th, DD):
        return math.inf if th[0] > edge else cost(th, DD)

    def grad_d(th, DD):
        g, h = grad(th, DD)
        return (g * np.nan, h * np.nan) if th[0] > edge else (g, h)

    out = pf.profile_interval(cost_d, grad_d, pf.Quadratic(S, Ei, bl.C), prior=no_prior, theta=t, D=D, i=0,
                              c_hat=cost(t, D), var_i=Sp[0, 0], s_pinv_ii=Sp[0, 0])
    assert out["closed"]
    assert edge - 1e-12 <= out["hi"] <= t[0] + half  # at the first diverged point found, inside the Wald bound
    assert out["lo"] == pytest.approx(t[0] - half, rel=1e-6, abs=1e-9)
    assert any(dev == math.inf for _, dev in out["points"])


def test_rows_report_the_union_of_the_profile_and_the_wald_interval():
    """``profile_rows`` on the exp parameter (profile asymmetric about the Wald interval): the
    interval reported holds both, its bounds are theirs, and both are kept beside it."""
    resid, jac, cost, grad, Z = problem(np.exp)
    t, D, bl = fit(resid, jac, Z)
    S, _, _ = reduced(bl)
    Sp = np.linalg.inv(S)
    var = 12.0 * np.diag(Sp)
    nom = 2.0
    half = 1.959963984540054 * math.sqrt(var[0])
    row = {"name": "x", "nominal": nom, "estimate": nom * math.exp(t[0]), "determined": True,
           "ci95": [nom * math.exp(t[0] - half), nom * math.exp(t[0] + half)]}
    table = [row]
    assert pf.profile_rows(table, [0], cost, grad=grad, bl=bl, reduced_fn=reduced, theta=t, D=D, var=var, S_pinv=Sp,
                           prior=no_prior, flag_factor=100.0) == 1
    lo_p, hi_p = row["ci95_profile"]
    lo_w, hi_w = row["ci95_wald"]
    assert row["interval"] == "profile+wald" and row["ci95"] == [min(lo_p, lo_w), max(hi_p, hi_w)]
    # the exp profile lies lower than the Wald interval (test above): each bound from the other one
    assert lo_p < lo_w and hi_p < hi_w
    assert row["ci95"][0] == lo_p and row["ci95"][1] == hi_w and row["determined"]
