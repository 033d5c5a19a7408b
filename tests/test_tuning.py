"""Tuning layer: gradients against central finite differences of real rollouts, forward vs
reverse mode, checkpointed vs plain, the optax loop (lowers the loss, resumes exactly), the
divergence guard, and config/bounds errors. Float64 (conftest), horizons of 500 control periods.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.task import revolutions_for

from cases import circle_case, two_joint_case
from hydrojax.arm import default_gains
from hydrojax.controllers import Gains
from hydrojax.types import PlantOptions
from tuning import losses, params
from tuning import solvers
from tuning.solvers import lbfgs

K_SHORT = 500  # control periods (0.5 s at L = 1 ms)


@pytest.fixture(scope="module")
def run():
    # The two-joint arm (base yaw and lift of the built-in arm, the wrist locked; tests/cases.py) on
    # 0.5 s of a joint motion from rest at the circle's joint speeds: the gradient's properties do
    # not depend on the arm, and its programs compile 2-3x faster than the six-joint arm's. The
    # encoder is not quantised here: the staircase makes the loss piecewise constant at the scale
    # of a finite-difference step (the tuner's gradient through it is the straight-through one).
    r = two_joint_case(K_SHORT, plant=PlantOptions(quantise=False))
    assert r.ref.q_d.shape[0] - 1 == K_SHORT
    return r


@pytest.fixture(scope="module")
def circle():
    """The built-in arm on 0.5 s of the circle: for the facts about the six-joint arm and its task."""
    return circle_case(revolutions_for(0.3), ramp=0.4, plant=PlantOptions(quantise=False))


@pytest.fixture(scope="module")
def setup(run):
    """θ-space loss around the defaults (box ×/÷ 1000: wide enough to reach divergence), and its
    compiled value+grad: reverse mode plain, forward and reverse mode through checkpointed
    segments; each compiled once for the module."""
    bounds = params.default_bounds(run.gains, 1000.0)
    w = losses.LossWeights()

    def make(rcfg):
        return lambda th: losses.tracking_loss(run.model, params.to_gains(th, bounds), run.ref, cfg=rcfg, weights=w)

    f = make(run.rcfg)
    return {
        "bounds": bounds,
        "f": f,
        "loss": jax.jit(lambda th: f(th)[0]),
        "rev": solvers.value_and_grad(f, "rev"),
        # forward mode through nested checkpoints; reverse mode with segments of 96 periods (500 =
        # 5 × 96 + 20: the last segment padded)
        "fwd": solvers.value_and_grad(make(dataclasses.replace(run.rcfg, segment=96)), "fwd"),
        "seg": solvers.value_and_grad(make(dataclasses.replace(run.rcfg, segment=96)), "rev"),
    }


def _random_gains(run, seed):
    """Gain sets near the defaults (±~15 % log-normal): stable and unsaturated over 0.5 s."""
    rng = np.random.default_rng(seed)
    return Gains(*(g * jnp.exp(0.15 * rng.standard_normal(g.shape)) for g in run.gains))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.slow
def test_gradient_matches_central_differences(run, setup, seed):
    """dL/d(m̄, ζ, ω_n) from reverse mode vs central differences, component by component."""
    bounds, (vg, _) = setup["bounds"], setup["rev"]
    g0 = _random_gains(run, seed)
    th0 = params.from_gains(g0, bounds)
    (loss0, aux), g_th = vg(th0)
    assert not bool(aux["diverged"]) and int(aux["saturated"]) == 0, "pick gains inside the stable, unsaturated range"
    # chain rule back to the gains: dL/dg = dL/dθ / (dg/dθ), computed by AD of to_gains itself
    dg_dth = jax.jvp(lambda t: params.to_gains(t, bounds), (th0,), (jax.tree.map(jnp.ones_like, th0),))[1]
    grad_g = np.concatenate([np.asarray(a / b) for a, b in zip(g_th, dg_dth)])
    # the differences of the loss alone, its own compiled program: the 216 evaluations took 1.8 s
    # against 17 s as value+grad calls (a seed after the first, 2026-12-18), and the check no
    # longer shares vg's program
    loss = setup["loss"]
    fd = np.zeros_like(grad_g)
    flat = np.asarray(params.flatten(g0))
    n = run.model.n
    # Step 3e-4 relative: the float64 loss of 500 steps of this stiff loop carries ~1e-13 relative
    # roundoff, so the central difference's error is ~1e-13·L/h + O(h²); measured on these gains,
    # h = 1e-5 gives 1e-5..7e-4 error from roundoff alone, h = 3e-4 stays near 1e-6 (truncation).
    for i in range(flat.size):
        h = 3e-4 * flat[i]
        vals = []
        for s in (+1, -1):
            x = flat.copy()
            x[i] += s * h
            vals.append(float(loss(params.from_gains(params.unflatten(jnp.asarray(x), n), bounds))))
        fd[i] = (vals[0] - vals[1]) / (2 * h)
    names = [f"{k}[joint {j + 1}]" for k in Gains._fields for j in range(n)]
    scale = np.linalg.norm(fd)
    rel = np.abs(grad_g - fd) / np.maximum(np.abs(fd), 1e-3 * scale)
    worst = int(np.argmax(rel))
    assert np.linalg.norm(grad_g - fd) / scale <= 1e-5, f"‖AD − FD‖/‖FD‖ = {np.linalg.norm(grad_g - fd) / scale:.2e}"
    assert rel[worst] <= 1e-5, f"dL/d{names[worst]}: AD {grad_g[worst]:.10e} vs FD {fd[worst]:.10e} (rel {rel[worst]:.2e})"


@pytest.mark.slow
def test_forward_reverse_and_checkpointed_gradients_agree(run, setup):
    th0 = params.from_gains(_random_gains(run, 7), setup["bounds"])
    (l_rev, _), g_rev = setup["rev"][0](th0)
    (l_fwd, _), g_fwd = setup["fwd"][0](th0)
    (l_seg, _), g_seg = setup["seg"][0](th0)
    g_rev, g_fwd, g_seg = (np.asarray(params.flatten(g)) for g in (g_rev, g_fwd, g_seg))
    scale = np.max(np.abs(g_rev))
    np.testing.assert_allclose(float(l_fwd), float(l_rev), rtol=1e-12, err_msg="loss, forward (segments) vs reverse mode")
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-9, atol=1e-12 * scale, err_msg="dL/dθ, forward (segments) vs reverse mode")
    np.testing.assert_allclose(float(l_seg), float(l_rev), rtol=1e-12, err_msg="loss, segment=96 vs plain")
    np.testing.assert_allclose(g_seg, g_rev, rtol=1e-11, atol=1e-13 * scale, err_msg="dL/dθ, segment=96 vs plain")


@pytest.mark.slow
def test_tuning_lowers_loss_and_resume_is_exact(setup, tmp_path):
    f, compiled = setup["f"], setup["rev"]
    th0 = jax.tree.map(jnp.zeros_like, setup["bounds"].lo)  # θ = 0: the defaults
    cfg = solvers.OptConfig(iterations=6, lr=0.1, checkpoint_every=2, patience=100)
    full = solvers.minimise(f, th0, cfg=cfg, checkpoint=tmp_path / "a.npz", progress=False, compiled=compiled)
    assert full.iterations == 6 and full.stopped == "iterations"
    assert full.best_loss < 0.8 * full.history["loss"][0], f"loss history {full.history['loss']}"
    part = solvers.minimise(f, th0, cfg=cfg, checkpoint=tmp_path / "b.npz", progress=False, compiled=compiled, stop_after=3)
    assert part.iterations == 3 and part.stopped == "interrupted"
    res = solvers.minimise(f, th0, cfg=cfg, checkpoint=tmp_path / "b.npz", resume=True, progress=False, compiled=compiled)
    assert res.iterations == 6
    for key in ("loss", "rms_mm", "max_mm", "grad_norm", "diverged"):
        assert res.history[key] == full.history[key], f"history[{key!r}] differs after resume"
    for name, a, b in zip(Gains._fields, res.theta, full.theta):
        assert np.array_equal(np.asarray(a), np.asarray(b)), f"theta.{name} differs after resume"
    for name, a, b in zip(Gains._fields, res.best_theta, full.best_theta):
        assert np.array_equal(np.asarray(a), np.asarray(b)), f"best_theta.{name} differs after resume"
    assert res.best_loss == full.best_loss
    assert compiled[1]() == 1, "value+grad retraced"


@pytest.mark.slow
def test_diverging_loss_is_finite_with_finite_gradient(run, setup):
    th = jax.tree.map(jnp.zeros_like, setup["bounds"].lo)
    th = th._replace(m_bar=th.m_bar + 8.0, omega_n=th.omega_n + 8.0)  # m̄, ω_n ≈ 1000×: blows up at ~50 ms
    for mode in ("rev", "fwd"):
        (loss, aux), g = setup[mode][0](th)
        assert bool(aux["diverged"]), "these gains were meant to diverge"
        assert int(aux["diverged_at"]) < K_SHORT
        assert np.isfinite(float(loss)) and float(loss) >= 1e3, f"{mode}: loss {float(loss)}"
        flat = np.asarray(params.flatten(g))
        assert np.all(np.isfinite(flat)), f"{mode}: non-finite gradient {flat}"
        # finite before the last-line zeroing too: the guard's freeze, not the zeroing, keeps it so
        assert int(aux["grad_nonfinite"]) == 0, f"{mode}: {int(aux['grad_nonfinite'])} non-finite entries zeroed"


def test_params_round_trip_and_bounds_errors():
    g0 = default_gains(6)
    b = params.default_bounds(g0, 10.0)
    th = params.from_gains(g0, b)
    back = params.to_gains(th, b)
    for name, x, y in zip(Gains._fields, back, g0):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-13, err_msg=name)
    g = params.to_gains(Gains(*(jnp.full(6, 40.0) * s for s in (1, -1, 1))), b)  # far out: still inside
    for name, x, lo, hi in zip(Gains._fields, g, b.lo, b.hi):
        assert np.all(np.asarray(x) >= np.asarray(lo)) and np.all(np.asarray(x) <= np.asarray(hi)), name
    lo, hi = b
    with pytest.raises(ValueError, match=r"lower bound of zeta for joint 3 must be finite and > 0"):
        params.check_bounds(params.GainBounds(lo._replace(zeta=lo.zeta.at[2].set(-0.1)), hi))
    with pytest.raises(ValueError, match=r"upper bound of m_bar for joint 1 must be finite and > 0"):
        params.check_bounds(params.GainBounds(lo, hi._replace(m_bar=hi.m_bar.at[0].set(0.0))))
    with pytest.raises(ValueError, match=r"bounds of omega_n for joint 5: lower bound .* must be < upper bound"):
        params.check_bounds(params.GainBounds(lo._replace(omega_n=lo.omega_n.at[4].set(1e4)), hi))


def test_bad_tuning_config_is_a_clear_error():
    from experiments.runtime import build, config

    with pytest.raises(config.ConfigError, match=r"tuning\.lo\.m_bar: bounds must be finite and > 0"):
        config.load(overrides={"tuning": {"lo": {"m_bar": -1.0}}})
    with pytest.raises(config.ConfigError, match=r"tuning\.lo\.zeta > tuning\.hi\.zeta for joint 2"):
        config.load(overrides={"tuning": {"lo": {"zeta": [0.1, 3.0, 0.1, 0.1, 0.1, 0.1]}, "hi": {"zeta": 2.0}}})
    with pytest.raises(config.ConfigError, match=r"tuning\.learning_rate: unknown key"):
        config.load(overrides={"tuning": {"learning_rate": 0.1}})
    with pytest.raises(config.ConfigError, match=r"tuning\.weights\.rms_z: unknown key"):
        config.load(overrides={"tuning": {"weights": {"rms_z": 1.0}}})
    with pytest.raises(config.ConfigError, match=r"tuning\.horizon"):
        config.load(overrides={"tuning": {"horizon": "half"}})
    # a start gain outside explicit bounds
    cfg = config.load(overrides={"tuning": {"hi": {"omega_n": 10.0}}})
    with pytest.raises(config.ConfigError, match=r"start gain omega_n of joint 1 = 20.0 is not inside"):
        build.make_bounds(cfg["tuning"], default_gains(6))


def _quadratic(center, scales, diverge_above=None, floor=0.0):
    """θ → (loss, aux): Σ scale_i (θ_i − c_i)², a badly scaled bowl with a known minimum; with
    ``diverge_above`` the 'rollout' diverges (huge loss, diverged flag) where θ.m_bar[0] > it."""
    c = jnp.asarray(center)
    s = jnp.asarray(scales)

    def f(th):
        x = params.flatten(th)
        loss = floor + jnp.sum(s * (x - c) ** 2)
        div = jnp.asarray(False) if diverge_above is None else x[0] > diverge_above
        loss = jnp.where(div, 1e6 + loss, loss)
        return loss, {"rms_mm": jnp.zeros(3), "max_mm": jnp.zeros(3), "diverged": div}

    return f


def test_convergence_test_stops_on_a_quadratic():
    rng = np.random.default_rng(0)
    c = rng.normal(size=18) * 0.5
    # 3 decades of curvature. (At 5 decades, condition 1e5, L-BFGS with 8 pairs and an inexact line
    # search needs ~√κ ≈ 300 iterations, like CG, and the test would time the method, not the stop.)
    scales = 10.0 ** rng.uniform(-1, 2, size=18)
    th0 = Gains(*(jnp.zeros(6) for _ in range(3)))
    res = solvers.minimise(_quadratic(c, scales), th0, cfg=solvers.OptConfig(iterations=200, gtol=1e-6, ftol=0.0),
                            progress=False)
    assert res.stopped == "gtol", res.stopped
    assert res.iterations < 200
    x = np.asarray(params.flatten(res.theta))
    np.testing.assert_allclose(x, c, atol=1e-5 / np.sqrt(scales.min()))
    # ftol is relative to the loss: a loss with a floor, as a tracking loss has
    res2 = solvers.minimise(_quadratic(c, scales, floor=1.0), th0, cfg=solvers.OptConfig(iterations=200, gtol=0.0, ftol=1e-3),
                             progress=False)
    assert res2.stopped in ("ftol", "no descent") and res2.iterations < 200


def test_backtracking_interpolates_the_quadratic_minimum():
    """The next trial is the minimiser of the quadratic through f(0), f'(0), f(α) (a closed form),
    kept within [α/10, α/2]."""
    f0, slope, c = 2.0, -3.0, 50.0  # f(a) = f0 + slope·a + c·a², minimum at a* = 0.03
    f = lambda a: f0 + slope * a + c * a * a  # noqa: E731
    assert lbfgs.backtrack(0.1, f0, slope, f(0.1)) == pytest.approx(0.03, rel=1e-12)
    assert lbfgs.backtrack(1.0, f0, slope, f(1.0)) == pytest.approx(0.1)  # a* = 0.03 < α/10
    assert lbfgs.backtrack(0.04, f0, slope, f0 + slope * 0.04 * 0.5) == pytest.approx(0.02)  # ≥ α/2: halved


def test_parts_run_side_by_side_equal_the_single_program():
    """``value_and_grad_parts`` (each term its own program, run in threads) gives the value, the
    merged aux and the gradient of the summed objective compiled as one program."""
    from tuning import grad, robust

    c = jnp.linspace(-1.0, 1.0, 6)
    parts = {
        "nominal": lambda th: (jnp.sum((th.m_bar - c) ** 2), {"terms": {"rms": jnp.sum(th.zeta ** 2)}, "diverged": False}),
        "risk": lambda th: (jnp.sum(jnp.exp(th.zeta * c)), {"plant_losses": th.zeta * 2.0}),
        "margin": lambda th: (jnp.sum(jnp.log1p(th.omega_n ** 2)), {"rho_margin": th.omega_n[0]}),
    }
    th = Gains(jnp.full(6, 0.3), jnp.linspace(0.0, 0.5, 6), jnp.full(6, -0.2))
    fn, traces = grad.value_and_grad_parts(parts, robust.combine, "rev")
    one, _ = grad.value_and_grad(lambda t: robust.combine({k: f(t) for k, f in parts.items()}), "rev")
    for _ in range(2):
        (loss, aux), g = fn(th)
    (loss1, aux1), g1 = one(th)
    assert traces() == 1
    np.testing.assert_allclose(float(loss), float(loss1), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(params.flatten(g)), np.asarray(params.flatten(g1)), rtol=1e-13, atol=1e-15)
    assert set(aux["terms"]) == {"rms", "risk", "margin"} and set(aux) == set(aux1)
    np.testing.assert_allclose(np.asarray(aux["plant_losses"]), np.asarray(aux1["plant_losses"]))
    assert int(aux["grad_nonfinite"]) == int(aux1["grad_nonfinite"]) == 0
    # a term whose gradient is not finite is zeroed alone: the other terms' gradient stays
    parts["margin"] = lambda th: (0.0 * jnp.sqrt(-1.0 - th.m_bar[0] ** 2), {"rho_margin": th.omega_n[0]})
    fn, _ = grad.value_and_grad_parts(parts, robust.combine, "rev")
    (_, aux), g = fn(th)
    assert int(aux["grad_nonfinite"]) == 1
    np.testing.assert_allclose(float(g.m_bar[0]), 2.0 * (0.3 - float(c[0])), rtol=1e-14)


def test_parts_compile_one_after_another_then_run_side_by_side():
    """The first call traces (and compiles) the parts in turn in the calling thread, one at a time;
    a later call with θ of the same shapes compiles nothing more; θ of new shapes compiles again
    one part at a time."""
    import threading

    from tuning import grad, robust

    seen = []  # (part, thread) at each trace

    def part(name, k):
        def f(th):
            seen.append((name, threading.current_thread()))
            return jnp.sum(k * th.m_bar ** 2 + th.zeta), ({"terms": {}} if name == "nominal" else {})
        return f

    parts = {name: part(name, k) for k, name in enumerate(("nominal", "risk", "margin"), start=1)}
    fn, traces = grad.value_and_grad_parts(parts, robust.combine, "rev")
    th = Gains(jnp.full(6, 0.3), jnp.linspace(0.0, 0.5, 6), jnp.full(6, -0.2))
    fn(th)
    assert [n for n, _ in seen] == ["nominal", "risk", "margin"]
    assert all(t is threading.main_thread() for _, t in seen)
    (loss, _), g = fn(th)
    assert traces() == 1 and len(seen) == 3
    np.testing.assert_allclose(float(loss), sum(k * 6 * 0.09 for k in (1, 2, 3)) + 3 * 1.5, rtol=1e-14)
    th2 = Gains(jnp.full(3, 0.3), jnp.zeros(3), jnp.zeros(3))
    fn(th2)
    assert [n for n, _ in seen[3:]] == ["nominal", "risk", "margin"] and all(t is threading.main_thread() for _, t in seen)


def test_a_step_into_divergence_is_rejected():
    """The minimum (θ₀ = 1) lies beyond a divergence edge at θ₀ = 0.3: every accepted point stays
    stable, trials past the edge are counted as rejected, and the run ends at the edge."""
    c = np.zeros(18)
    c[0] = 1.0
    th0 = Gains(*(jnp.zeros(6) for _ in range(3)))
    cfg = solvers.OptConfig(iterations=30, max_step=2.0)
    res = solvers.minimise(_quadratic(c, np.ones(18), diverge_above=0.3), th0, cfg=cfg, progress=False)
    assert not any(res.history["diverged"])
    assert sum(res.history["rejected"]) >= 1
    x = np.asarray(params.flatten(res.theta))
    assert 0.25 < x[0] <= 0.3, x[0]
    for method in ("adam",):
        r = solvers.minimise(_quadratic(c, np.ones(18), diverge_above=0.3), th0,
                              cfg=dataclasses.replace(cfg, method=method, lr=0.2), progress=False)
        assert not any(r.history["diverged"]) and np.asarray(params.flatten(r.theta))[0] <= 0.3


@pytest.mark.slow
def test_lbfgs_tunes_the_closed_loop_and_stops_by_a_test(setup):
    """On the short closed-loop horizon the default loop lowers the loss and stops by its
    convergence test, not the cap."""
    f, compiled = setup["f"], setup["rev"]
    th0 = jax.tree.map(jnp.zeros_like, setup["bounds"].lo)
    res = solvers.minimise(f, th0, cfg=solvers.OptConfig(iterations=40, ftol=1e-2), progress=False, compiled=compiled)
    assert res.stopped in ("ftol", "gtol", "no descent"), res.stopped
    assert res.best_loss < 0.7 * res.history["loss"][0]


@pytest.mark.slow
def test_robust_objective_gradient_matches_central_differences(run):
    """Entropic risk (the default) over 2 sampled plants (windows) + the stability-margin hinge
    (active: target below the loop's ρ) + the price of the held joints' integral rate: reverse mode
    against central differences (float64). The nominal term is the
    tracking loss checked above, left out here (a zero) to keep the program small."""
    from hydrojax.analysis import stability
    from tuning import plants
    from tuning import robust

    bounds = params.default_bounds(run.gains, 10.0)
    w = losses.LossWeights()
    spec = plants.parse_spec({})
    models = plants.sample_models(run.model, spec, jax.random.PRNGKey(3), N=2)
    opts = dataclasses.replace(run.rcfg.plant, dead_zone=True, hysteresis=True, friction=True)
    wref = losses.windows(run.ref, 1, 150)
    ops = stability.operating_points(run.model, run.ref.q_d, run.rcfg, n_points=3)
    rspec = robust.RobustSpec(models=models, axes=plants.batch_axes(run.model, spec), wref=wref,
                              rcfg=dataclasses.replace(run.rcfg, plant=opts), skip=10, risk="entropic", alpha=0.5,
                              w_risk=1.0, ops=ops, margin_rcfg=run.rcfg, margin_factor=2.0, rho_target=0.99,
                              w_margin=100.0, temperature=0.5,
                              # the lift priced (on this motion no joint is held: held_joints is tested on the circle)
                              w_integral=jnp.asarray([0.0, 0.1]),
                              integral_ref=robust.integral_rate(run.gains._replace(omega_n=run.gains.omega_n * 1.1)))
    nominal = lambda th: (0.0 * th.m_bar[0], {"terms": {}})  # noqa: E731
    f = robust.robust_objective(nominal, run.model, lambda th: params.to_gains(th, bounds), weights=w, spec=rspec)
    th0 = params.from_gains(run.gains, bounds)
    vg = jax.jit(jax.value_and_grad(f, has_aux=True))
    (loss, aux), g = vg(th0)
    assert float(aux["terms"]["margin"]) > 0 and float(aux["terms"]["risk"]) > 0 and float(aux["terms"]["integral"]) != 0
    g = np.asarray(params.flatten(g))
    x0 = np.asarray(params.flatten(th0))
    fl = lambda x: float(vg(params.unflatten(jnp.asarray(x), run.model.n))[0][0])  # noqa: E731 (the one compiled program)
    # directional derivatives along 4 random unit directions (as jax.test_util.check_grads does):
    # every component of the gradient enters each, at 8 evaluations instead of 36
    rng = np.random.default_rng(0)
    for _ in range(4):
        v = rng.standard_normal(x0.size)
        v /= np.linalg.norm(v)
        # h = 1e-3 in θ (log gains): the objective's roundoff gives 1e-5..1e-4 of error at h <= 1e-5
        # and 2e-8..1e-7 at 1e-3 (truncation), measured along these directions (2026-12-18)
        h = 1e-3
        fd = (fl(x0 + h * v) - fl(x0 - h * v)) / (2 * h)
        ad = float(g @ v)
        err = abs(ad - fd) / np.linalg.norm(g)
        assert err <= 1e-5, f"along a random direction: AD {ad:.10e} vs FD {fd:.10e} (|Δ|/‖∇‖ = {err:.2e})"


@pytest.mark.slow
def test_integral_price_is_a_constant_price_per_e_fold_of_ki_over_kp(circle):
    """The price of integral action against its closed form: Σ_j w_j log(r_j/r0_j) with
    r = Ki/Kp of the PID form (tdc_to_pid), zero at the start, d/d log ω_n = w_j = −d/d log ζ and
    d/d log m̄ = 0 per joint. Held joints: the wrist roll (its reference does not move on the circle)
    is one, the base yaw (the fastest joint) is not."""
    from hydrojax.controllers.gains import tdc_to_pid
    from tuning import robust

    g0, n = circle.gains, circle.model.n
    held = robust.held_joints(circle.model, circle.ref.q_d, circle.rcfg.L)
    assert held[4] and not held[0], held
    w = 0.3 * held + 0.01 * np.arange(n)
    ref = robust.integral_rate(g0)
    pid = tdc_to_pid(g0, circle.rcfg.L)
    np.testing.assert_allclose(ref, pid.Ki / pid.Kp, rtol=1e-14)
    assert float(robust.integral_price(g0, ref, w)) == 0.0
    g1 = g0._replace(omega_n=g0.omega_n * jnp.exp(jnp.arange(n) / 10.0), zeta=g0.zeta * 2.0)
    np.testing.assert_allclose(float(robust.integral_price(g1, ref, w)), np.sum(w * (np.arange(n) / 10.0 - np.log(2.0))),
                               rtol=1e-13)
    grad = jax.grad(lambda lg: robust.integral_price(Gains(*(jnp.exp(x) for x in lg)), ref, w))(
        Gains(*(jnp.log(x) for x in g1)))
    np.testing.assert_allclose(grad.omega_n, w, rtol=1e-13)
    np.testing.assert_allclose(grad.zeta, -w, rtol=1e-13)
    np.testing.assert_array_equal(grad.m_bar, 0.0)


@pytest.mark.slow
def test_windows_of_a_path_with_an_orientation_per_sample(run):
    """A reference whose orientation changes along the path (R_d per sample, as on this arm's
    motion) is windowed with its orientations: the windowed loss equals the mean of the tracking
    losses of the windows sliced by hand."""
    from hydrojax.task import Reference

    w = losses.LossWeights()
    wref = losses.windows(run.ref, 2, 60, first=100)
    assert wref.R_d.shape == (2, 61, 3, 3)
    loss, aux = jax.jit(lambda g: losses.windowed_loss(run.model, g, wref, cfg=run.rcfg, weights=w, skip=5))(run.gains)
    one = jax.jit(lambda g, r: losses.tracking_loss(run.model, g, r, cfg=run.rcfg, weights=w, skip=5)[0])
    starts = (100, run.ref.q_d.shape[0] - 1 - 60)
    by_hand = [float(one(run.gains, Reference(*(x[s:s + 61] for x in run.ref[:4])))) for s in starts]  # t, p_d, R_d, q_d
    np.testing.assert_allclose(float(loss), np.mean(by_hand), rtol=1e-12)
    assert not bool(aux["diverged"])
