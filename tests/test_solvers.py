"""tuning.solvers: every ``Stopped`` reason of ``minimise`` reached on a toy problem, resume bit for
bit, the init/update pairs used on their own, and Levenberg-Marquardt against closed forms.
Float64 (conftest); the losses compile in milliseconds."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.controllers import Gains
from tuning import params, solvers
from tuning.solvers import Stopped, adam, lbfgs, lm

TH0 = Gains(jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
C = jnp.linspace(-0.5, 0.7, 9)
SCALES = jnp.asarray(10.0 ** np.linspace(-1, 1, 9))


def _aux(loss, diverged=False):
    return {"rms_mm": jnp.zeros(3) + loss, "max_mm": jnp.zeros(3), "diverged": jnp.asarray(diverged)}


def quadratic(theta, floor=0.0):
    """floor + Σ s_i (x_i − c_i)², x = θ flattened (9,)."""
    x = params.flatten(theta)
    loss = floor + jnp.sum(SCALES * (x - C) ** 2)
    return loss, _aux(loss)


def flat(theta):
    """A constant loss whose gradient is not zero (as a quantiser's staircase with the straight-through
    gradient): no step can decrease it."""
    x = params.flatten(theta)
    loss = 1.0 + jnp.sum(x - jax.lax.stop_gradient(x))
    return loss, _aux(loss)


def _run(fun, **kw):
    return solvers.minimise(fun, TH0, progress=False, **kw)


def test_each_stopping_reason_is_reachable():
    cfg = solvers.OptConfig
    assert _run(quadratic, cfg=cfg(iterations=100, gtol=1e-8, ftol=0.0)).stopped is Stopped.GTOL
    assert _run(lambda t: quadratic(t, floor=1.0), cfg=cfg(iterations=100, gtol=0.0, ftol=1e-3)).stopped is Stopped.FTOL
    r = _run(flat, cfg=cfg(iterations=100, gtol=0.0, ftol=0.0))
    assert r.stopped is Stopped.NO_DESCENT and r.iterations == 0 and r.evaluations == 1 + cfg().max_trials
    for method in solvers.METHODS:
        r = _run(quadratic, cfg=cfg(method=method, iterations=3, gtol=0.0, ftol=0.0))
        assert r.stopped is Stopped.ITERATIONS and r.iterations == 3
        r = _run(quadratic, cfg=cfg(method=method, iterations=10, gtol=0.0, ftol=0.0), stop_after=2)
        assert r.stopped is Stopped.INTERRUPTED and r.iterations == 2
        r = _run(quadratic, cfg=cfg(method=method, iterations=10, gtol=0.0, ftol=0.0), time_budget=1e-9)
        assert r.stopped is Stopped.BUDGET and r.iterations == 1
    # the searches: their rollout budget, or a target loss
    fb = solvers.batched(lambda x: quadratic(params.unflatten(x, 3))[0])
    for method in solvers.SEARCHES:
        r = solvers.minimise(None, TH0, cfg=solvers.EsConfig(method=method, budget=41, lam=8), compiled=fb)
        assert r.stopped is Stopped.BUDGET and r.evaluations == 41 and r.iterations == 5
        assert r.best_loss < float(quadratic(TH0)[0])
        r = solvers.minimise(quadratic, TH0, cfg=solvers.EsConfig(method=method, budget=10**4, target=1.0))
        assert r.stopped is Stopped.TARGET and r.best_loss <= 1.0


def test_stopped_keeps_todays_strings():
    assert [s.value for s in Stopped] == ["ftol", "gtol", "no descent", "iterations", "interrupted", "time budget",
                                          "target"]
    assert Stopped.NO_DESCENT == "no descent" and f"{Stopped.BUDGET}" == "time budget"
    assert json.dumps({"stopped": Stopped.ITERATIONS}) == '{"stopped": "iterations"}'


@pytest.mark.parametrize("method", ["lbfgs", "adam"])
def test_resume_is_bit_for_bit(tmp_path, method):
    cfg = solvers.OptConfig(method=method, iterations=9, gtol=0.0, ftol=0.0, lr=0.1, checkpoint_every=2)
    compiled = solvers.value_and_grad(quadratic)
    full = _run(quadratic, cfg=cfg, compiled=compiled)
    part = _run(quadratic, cfg=cfg, compiled=compiled, checkpoint=tmp_path / "c.npz", stop_after=5)
    assert part.stopped is Stopped.INTERRUPTED and part.iterations == 5
    res = _run(quadratic, cfg=cfg, compiled=compiled, checkpoint=tmp_path / "c.npz", resume=True)
    assert res.stopped == full.stopped and res.iterations == full.iterations == 9
    assert full.evaluations == part.evaluations + res.evaluations
    for key in solvers.solution.HISTORY:
        if key != "seconds":
            assert res.history[key] == full.history[key], key
    for a, b in zip(res.theta + res.best_theta, full.theta + full.best_theta):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert res.best_loss == full.best_loss and compiled[1]() == 1
    with pytest.raises(solvers.CheckpointError, match="written by the"):
        other = "adam" if method == "lbfgs" else "lbfgs"
        _run(quadratic, cfg=solvers.OptConfig(method=other), checkpoint=tmp_path / "c.npz", resume=True)


def test_pairs_step_on_their_own():
    """init/update as optax's: L-BFGS solves a 2-d quadratic (exact line search not needed); Adam
    lowers it; a rejected trial (diverged) leaves the point."""
    A = np.diag([1.0, 10.0])

    def evaluate(x, diverge=False):
        f = 0.5 * float(x @ A @ x)
        return solvers.Trial(f, A @ x, {"diverged": diverge}, not diverge, 0.0)

    cfg = solvers.OptConfig(max_step=10.0)
    x0 = np.array([1.0, 1.0])
    st = lbfgs.init(x0, *evaluate(x0)[:2])
    for _ in range(30):
        st, step = lbfgs.update(st, evaluate, cfg=cfg)
        if not step.accepted or np.max(np.abs(st.g)) < 1e-10:
            break
    np.testing.assert_allclose(st.x, 0.0, atol=1e-8)
    sa = adam.init(x0, *evaluate(x0)[:2], cfg=solvers.OptConfig(lr=0.1))
    for _ in range(20):
        sa, step = adam.update(sa, evaluate, cfg=solvers.OptConfig(lr=0.1))
    assert step.accepted and sa.f < 0.5 * evaluate(x0).f
    st2, step = lbfgs.update(st._replace(x=x0, f=evaluate(x0).f, g=evaluate(x0).g),
                             lambda x: evaluate(x, diverge=True), cfg=cfg)
    assert not step.accepted and step.rejected == step.trials and np.array_equal(st2.x, x0)


def test_lm_solves_linear_least_squares_in_one_step():
    """r(x) = A x − b: without damping (mu = 0) one update lands on the normal equations' solution."""
    rng = np.random.default_rng(1)
    A, b = rng.normal(size=(12, 4)), rng.normal(size=12)
    cost, linearise, solve = lm.dense(lambda x: jnp.asarray(A) @ x - jnp.asarray(b))
    st = lm.init(jnp.zeros(4), cost, mu=0.0)
    st, step = lm.update(st, cost=cost, linearise=linearise, solve=solve)
    x_star = np.linalg.lstsq(A, b, rcond=None)[0]
    assert step.accepted and step.tries == 1
    np.testing.assert_allclose(np.asarray(st.x), x_star, rtol=1e-12, atol=1e-12)
    r = A @ x_star - b
    assert st.cost == pytest.approx(0.5 * r @ r, rel=1e-12)
    st, step = lm.update(st, cost=cost, linearise=linearise, solve=solve)  # at the minimum: nothing decreases
    assert not step.accepted and st.mu > 0


def test_lm_reaches_the_rosenbrock_minimum():
    """r = (10 (x₂ − x₁²), 1 − x₁) from (−1.2, 1): the minimum (1, 1), cost 0."""
    cost, linearise, solve = lm.dense(lambda x: jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]]))
    st = lm.init(jnp.asarray([-1.2, 1.0]), cost)
    for _ in range(100):
        st, step = lm.update(st, cost=cost, linearise=linearise, solve=solve)
        if not step.accepted or st.cost < 1e-24:
            break
    np.testing.assert_allclose(np.asarray(st.x), [1.0, 1.0], atol=1e-10)


def test_identify_lbfgs_fit_crosses_a_far_quadratic_and_says_why_it_stopped():
    """identify's L-BFGS option (``tuning.ident_fit.lbfgs_fit``: the hand L-BFGS under the one
    driver ``minimise``, over a flat point, no trust region) on ½ (z − z*)ᵀ H (z − z*) with z* thousands of units away, H well conditioned (a preconditioned
    fit): it reaches z* (the closed form) in a few dozen iterations and stops on GTOL, FTOL or
    NO_DESCENT; capped at 2 iterations it stops on ITERATIONS short of z*. A non-finite trial is
    rejected, never accepted."""
    from tuning.ident_fit import lbfgs_fit

    rng = np.random.default_rng(4)
    Q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    H = Q @ np.diag(np.linspace(0.5, 2.0, 12)) @ Q.T
    z_star = 3000.0 * rng.normal(size=12)
    Hj, zj = jnp.asarray(H), jnp.asarray(z_star)

    def vg(z):
        d = z - zj
        f = 0.5 * d @ Hj @ d
        return (f, {"diverged": ~jnp.isfinite(f)}), Hj @ d

    z, costs, why = lbfgs_fit((vg, lambda: 1), jnp.zeros(12), 60)
    np.testing.assert_allclose(np.asarray(z), z_star, rtol=0, atol=1e-4 * np.abs(z_star).max())
    assert why in (Stopped.GTOL, Stopped.FTOL, Stopped.NO_DESCENT) and len(costs) - 1 < 60
    assert all(b <= a for a, b in zip(costs, costs[1:]))  # only decreases are accepted
    z2, costs2, why2 = lbfgs_fit((vg, lambda: 1), jnp.zeros(12), 2)
    assert why2 == Stopped.ITERATIONS and len(costs2) == 3 and costs2[-1] > 1e-6 * costs2[0]

    def vg_wall(z):  # non-finite beyond |z|∞ = 10: the minimum at z* is out of reach
        (f, _), g = vg(z)
        f = jnp.where(jnp.max(jnp.abs(z)) > 10.0, jnp.nan, f)
        return (f, {"diverged": ~jnp.isfinite(f)}), g

    z3, costs3, _ = lbfgs_fit((vg_wall, lambda: 1), jnp.zeros(12), 20)
    assert np.max(np.abs(np.asarray(z3))) <= 10.0 and np.all(np.isfinite(costs3))


def test_minimise_runs_levenberg_marquardt_on_a_least_squares_problem():
    """``minimise`` with an ``LMConfig`` (identify's path): on the Rosenbrock residuals it reaches
    the minimum (1, 1), the cost falling at every iteration; the problem's ``predicted`` below
    its ``threshold`` stops it as converged (GTOL) before any step; a threshold no drop reaches
    stalls it after ``patience`` iterations (FTOL); the cap gives ITERATIONS; ``refine`` sees
    each accepted step's drop."""
    from tuning.solvers import LMConfig, minimise

    cost, linearise, solve = lm.dense(lambda x: jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]]))
    x0 = jnp.asarray([-1.2, 1.0])
    sol = minimise(None, x0, cfg=LMConfig(iterations=200), problem=lm.Problem(cost, linearise, solve), progress=False)
    np.testing.assert_allclose(np.asarray(sol.theta), [1.0, 1.0], atol=1e-8)
    assert all(b < a for a, b in zip(sol.history["loss"], sol.history["loss"][1:]))
    assert sol.stopped in (Stopped.NO_DESCENT, Stopped.ITERATIONS) or sol.best_loss < 1e-20
    pb = lm.Problem(cost, linearise, solve, threshold=lambda x: 1.0, predicted=lambda lin, x: 0.5)
    sol = minimise(None, x0, cfg=LMConfig(iterations=50), problem=pb, progress=False)
    assert sol.stopped == Stopped.GTOL and sol.iterations == 0
    drops = []
    pb = lm.Problem(cost, linearise, solve, threshold=lambda x: 1e30,
                    refine=lambda st, lin, drop: drops.append(drop) or st)
    sol = minimise(None, x0, cfg=LMConfig(iterations=50, patience=2), problem=pb, progress=False)
    assert sol.stopped == Stopped.FTOL and sol.iterations == 2 and len(drops) == 2 and all(d > 0 for d in drops)
    sol = minimise(None, x0, cfg=LMConfig(iterations=1), problem=lm.Problem(cost, linearise, solve), progress=False)
    assert sol.stopped == Stopped.ITERATIONS and sol.iterations == 1
    with pytest.raises(ValueError, match="least-squares problem"):
        minimise(None, x0, cfg=LMConfig())
