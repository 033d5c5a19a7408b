"""Profile-likelihood intervals for the non-smooth parameters of identification (``tuning.identify``):
dead zone, valve threshold and hysteresis, Coulomb friction level. The interval reported for them
is the union of the profile and the Wald interval (``profile_rows``).

Their residuals bend sharply in the parameter (a smoothed corner of the valve or friction
characteristic), so the Gauss-Newton / HAC interval θ̂ ± 1.96 σ, exact for a residual linear in
θ, can be too narrow or too wide. The profile interval fixes θ_i at values around θ̂_i, re-fits
every other unknown (the other log-factors and each window's start corrections) and keeps the
values whose cost rise is within the χ²₁ 95 % quantile:

    dev_i(θ_i) = 2 (c(θ_i) − ĉ) · (S⁺)_ii / Var_i  ≤  3.841,

c the fit's objective (½ rᵀr of the whitened residuals plus its weak prior), S the Schur
complement of the start corrections (the θ information), Var_i the variance the fit reports
(HAC or window sandwich, never below Gauss-Newton's s² (S⁺)_ii). For a model linear in θ the
cost rise is ½ δ² / (S⁺)_ii, so dev = δ² / Var_i and the profile interval is the reported
Wald interval exactly; the factor (S⁺)_ii / Var_i is the calibration of a likelihood ratio under
correlated, misspecified residuals for a scalar parameter (Kent 1982, *Robust properties of
likelihood ratio tests*, Biometrika 69: LR → (Var_robust / Var_model) χ²₁), i.e. the same
correlation time and estimated σ as the Wald intervals.

Re-fit (``profile_point``): from the estimate, θ_i is moved to its value and the others along the
Gauss-Newton conditional direction (the quadratic model of the final normal-equation blocks), then
``refits`` chord steps: the gradients exact at the current point (one reverse-mode pass over the
windows, a few replays' cost), the curvature kept from the estimate (the blocks already formed),
each step kept only if the cost falls. A re-fit that stops short over-states the cost and so
narrows the interval: the steps are counted in the result. A value where the replay diverges
(the cost not finite) lies outside the interval; the search bisects toward it, and a bound that
falls between a last point inside and a diverged one is put at the diverged one.

Search (``profile_interval``): per side, the first point at the Wald bound θ̂_i ± 1.96 σ_i, then
secant steps on the signed root deviance √dev (linear in θ_i for a linear model: exact in one
step) toward √3.841, at most ``max_points`` per side, never beyond ``reach`` Wald half-widths
(the grid): a side whose deviance stays below 3.841 there is reported open (``closed`` False).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

CHI2_1_95 = 3.841458820694124  # χ²₁ 95 % quantile (1.959964²)
PROFILED = ("dead_zone", "threshold", "hysteresis", "F_c")


class Quadratic:
    """The fit's quadratic model at the estimate: S (p, p) Schur complement of the start
    corrections, Ei (B, k, k) the corrections' inverse blocks, C (B, p, k) (``ident_fit.reduced``
    of the final ``Blocks``)."""

    def __init__(self, S, Ei, C):
        self.S, self.Ei, self.C = np.asarray(S), np.asarray(Ei), np.asarray(C)

    def step(self, g, h, prior_g, prior_h, i: int, dth_i: float):
        """(Δθ (p,), ΔD (B, k)) minimising the quadratic model with gradients g (B, p) [per window,
        summed] and h (B, k) at the current point, prior gradient prior_g (p,) and prior
        curvature prior_h (p,), subject to Δθ_i = dth_i."""
        p = self.S.shape[0]
        CEi = self.C @ self.Ei
        b = np.asarray(g).sum(0) - np.einsum("bpk,bk->p", CEi, np.asarray(h)) + prior_g
        S = self.S + np.diag(prior_h)
        rest = np.arange(p) != i
        dth = np.zeros(p)
        dth[i] = dth_i
        if rest.any():
            rhs = -(b[rest] + S[rest, i] * dth_i)
            dth[rest] = np.linalg.lstsq(S[np.ix_(rest, rest)], rhs, rcond=1e-13)[0]
        dD = -np.einsum("bkl,bl->bk", self.Ei, np.asarray(h) + np.einsum("bpk,p->bk", self.C, dth))
        return dth, dD


def profile_point(cost: Callable, grad: Callable, quad: Quadratic, *, prior, theta, D, i: int, value: float,
                  refits: int = 2):
    """Profile cost at θ_i = value: (cost, θ (p,), D (B, k), chord steps kept).

    cost(θ, D) -> float, the fit's data cost ½ rᵀr; grad(θ, D) -> (g (B, p), h (B, k)), its
    gradients per window; prior(θ) -> (value, gradient (p,), curvature (p,)) of the fit's prior
    term; theta (p,), D (B, k): the start (the estimate, or a profile point nearer to it)."""
    theta, D = np.asarray(theta, float), np.asarray(D, float)
    g, h = grad(theta, D)
    pv, pg, ph = prior(theta)
    dth, dD = quad.step(g, h, pg, ph, i, value - theta[i])
    theta, D = theta + dth, D + dD
    c = cost(theta, D) + prior(theta)[0]
    kept = 0
    if not np.isfinite(c):  # the replay diverges there: that value is excluded, no re-fit from it
        return math.inf, theta, D, kept
    for _ in range(refits):
        g, h = grad(theta, D)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(h))):
            break
        pv, pg, ph = prior(theta)
        dth, dD = quad.step(g, h, pg, ph, i, 0.0)
        for frac in (1.0, 0.5, 0.25):
            t2, D2 = theta + frac * dth, D + frac * dD
            c2 = cost(t2, D2) + prior(t2)[0]
            if np.isfinite(c2) and c2 < c:
                theta, D, c = t2, D2, c2
                kept += 1
                break
        else:
            break
    return c, theta, D, kept


def profile_interval(cost: Callable, grad: Callable, quad: Quadratic, *, prior, theta, D, i: int, c_hat: float,
                     var_i: float, s_pinv_ii: float, refits: int = 2, max_points: int = 3, reach: float = 4.0) -> dict:
    """The profile 95 % interval of θ_i (log-factor) around the estimate (module doc).

    c_hat: the objective at the estimate; var_i: the reported variance of θ_i; s_pinv_ii: (S⁺)_ii.
    Returns {"lo", "hi": bounds on θ_i (∓inf where a side is open), "closed": both sides closed,
    "points": [[θ_i, dev]] evaluated, "refits_kept": chord steps kept}."""
    theta = np.asarray(theta, float)
    half = math.sqrt(CHI2_1_95 * var_i)  # the Wald half-width
    scale = s_pinv_ii / var_i
    root = math.sqrt(CHI2_1_95)
    points, kept, bound = [], 0, {}
    for side in (-1.0, 1.0):
        pts = {0.0: (0.0, theta, D)}  # δ ≥ 0 on this side -> (√dev, θ, D)
        delta, found = half, None
        for _ in range(max_points):
            d_start = max((d for d in pts if d < delta), default=0.0)  # warm start: the nearest point inside
            c, t_p, D_p, k = profile_point(cost, grad, quad, prior=prior, theta=pts[d_start][1], D=pts[d_start][2],
                                           i=i, value=theta[i] + side * delta, refits=refits)
            kept += k
            dev = max(2.0 * (c - c_hat) * scale, 0.0)
            points.append([float(theta[i] + side * delta), float(dev)])
            pts[delta] = (math.sqrt(dev), t_p, D_p)
            if abs(math.sqrt(dev) - root) < 0.01 * root:
                found = delta
                break
            inside = max((d for d, q in pts.items() if q[0] < root), default=0.0)
            outside = min((d for d, q in pts.items() if q[0] >= root), default=math.inf)
            if outside == math.inf and delta >= reach * half:
                break  # open on the grid
            d0, d1 = (inside, outside) if outside < math.inf else sorted(pts)[-2:]
            r0, r1 = pts[d0][0], pts[d1][0]
            if not math.isfinite(r1):  # a diverged replay outside: bisect toward it
                nxt = 0.5 * (d0 + d1)
            else:
                nxt = d1 + (root - r1) * (d1 - d0) / (r1 - r0) if r1 > r0 else 2.0 * d1
            delta = min(max(nxt, 0.05 * half), reach * half, outside)
        if found is None:
            inside = max((d for d, q in pts.items() if q[0] < root), default=0.0)
            outside = min((d for d, q in pts.items() if q[0] >= root), default=math.inf)
            if outside < math.inf:  # √dev linear between the last point inside and the first outside
                r0, r1 = pts[inside][0], pts[outside][0]
                # where the point outside diverged, the crossing is somewhere before it: the
                # wider bound is the one that cannot be too narrow
                found = inside + (root - r0) * (outside - inside) / (r1 - r0) if math.isfinite(r1) else outside
            else:
                found = math.inf
        bound[side] = found
    return {"lo": float(theta[i] - bound[-1.0]), "hi": float(theta[i] + bound[1.0]),
            "closed": bool(math.isfinite(bound[-1.0]) and math.isfinite(bound[1.0])),
            "points": points, "refits_kept": kept}


def log_prior(prior_w: float, bound: float):
    """prior(θ) -> (value, gradient (p,), Gauss-Newton curvature (p,)) of the fit's weak prior
    ½ prior_w |φ|² on the unclamped log-factors φ = bound·atanh(θ / bound) (``tuning.identify``)."""

    def prior(theta):
        x = np.clip(np.asarray(theta, float) / bound, -1 + 1e-12, 1 - 1e-12)
        phi, dphi = bound * np.arctanh(x), 1.0 / (1.0 - x * x)
        return 0.5 * prior_w * float(np.sum(phi**2)), prior_w * phi * dphi, prior_w * dphi**2

    return prior


def profile_rows(table: list, which, cost, *, grad, bl, reduced_fn, theta, D, var, S_pinv, prior, flag_factor: float,
                 refits: int = 2, progress=None) -> int:
    """Profile intervals for the rows of ``table`` (``tuning.identify``'s result rows, aligned
    with θ) whose indices are in ``which``: "ci95" becomes the union of the profile and the Wald
    interval, "ci95_profile" and "ci95_wald" keep the two, "interval" says "profile+wald";
    "profile" holds the points ([θ_i, dev]), whether both sides closed within the grid, and the
    chord steps kept. The union, because each can fall short on a non-smooth cost: the Wald
    interval where the cost bends away from its quadratic model, the profile where a re-fit stops
    short of the conditional optimum (the cost rise over-stated, the interval narrowed: on hidden
    nonlinear plants the profile intervals came out several times narrower than the Wald ones
    and held the truth less often). A side open on the grid leaves the row undetermined (the data
    do not bound it there), as does an interval wider than ``flag_factor`` on a side. Returns
    the number of rows profiled."""
    import math as m

    if not which:
        return 0
    S, _, Ei = reduced_fn(bl)
    quad = Quadratic(S, Ei, bl.C)
    c_hat = cost(theta, D) + prior(theta)[0]
    for n_done, i in enumerate(which):
        row = table[i]
        out = profile_interval(cost, grad, quad, prior=prior, theta=theta, D=D, i=i, c_hat=c_hat, var_i=float(var[i]),
                               s_pinv_ii=float(S_pinv[i, i]), refits=refits)
        nom = row["nominal"]
        lo = nom * m.exp(max(out["lo"], -700.0)) if m.isfinite(out["lo"]) else 0.0
        hi = nom * m.exp(min(out["hi"], 700.0)) if m.isfinite(out["hi"]) else m.inf
        wald = row["ci95"]
        both = [min(lo, wald[0]), max(hi, wald[1])]
        wide = max(m.log(row["estimate"] / both[0]) if both[0] > 0 else m.inf,
                   m.log(both[1] / row["estimate"])) > m.log(flag_factor)
        row["ci95_wald"], row["ci95_profile"], row["ci95"], row["interval"] = wald, [lo, hi], both, "profile+wald"
        row["profile"] = {"closed": out["closed"], "points_log_factor_deviance": out["points"],
                          "refits_kept": out["refits_kept"]}
        row["determined"] = bool(row["determined"] and out["closed"] and not wide)
        if progress:
            progress(f"profile {n_done + 1}/{len(which)} {row['name']}: profile [{lo:.4g}, {hi:.4g}]"
                     + ("" if out["closed"] else " (open on the grid)") + f", Wald [{row['ci95_wald'][0]:.4g}, "
                     f"{row['ci95_wald'][1]:.4g}], {len(out['points'])} points")
    return len(which)
