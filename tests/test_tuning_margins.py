"""The loop-margin hinges of the robust objective (``tuning.robust.loop_margin_penalty``): their
gradient against central differences, and a gain set short of the phase-margin target costing
more than the same gains moved inside it (float64, the two-joint test arm)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cases import two_joint_case
from hydrojax.analysis import response, smooth_margins, stability
from hydrojax.controllers import Gains
from tuning import losses, robust


@pytest.fixture(scope="module")
def setup():
    case = two_joint_case(600)
    ops = stability.operating_points(case.model, case.ref.q_d, case.rcfg, n_points=2)
    f = jnp.asarray(response.frequency_grid(case.rcfg.L, per_decade=40))
    return case, ops, f


# one program for every call of _pm with arrays of the same shapes (a jit of a new lambda per call
# traced and compiled the margins anew each time)
_pm_program = jax.jit(smooth_margins.phase_margins_smooth, static_argnames=("cfg",))


def _pm(case, ops, f, gains):
    return np.asarray(_pm_program(case.model, gains, case.rcfg, ops, f))


def _penalty(case, ops, f, pm_target=45.0, gm_target=6.0):
    return lambda g: robust.loop_margin_penalty(case.model, g, case.rcfg, ops=ops, f_hz=f, pm_target_deg=pm_target, gm_target_db=gm_target, weight=1.0)[0]


def test_loop_margin_hinges_gradient_matches_central_differences(setup):
    """Targets set above the loops' margins, so both hinges are active on both joints."""
    case, ops, f = setup
    pm = _pm(case, ops, f, case.gains)
    fun = _penalty(case, ops, f, pm_target=float(pm.max()) + 20.0, gm_target=40.0)
    val, grad = jax.jit(jax.value_and_grad(fun))(case.gains)
    assert float(val) > 1.0
    fj = jax.jit(fun)
    for name in Gains._fields:
        x = np.asarray(getattr(case.gains, name))
        for i in range(x.size):
            step = 1e-5 * abs(x[i])
            up, dn = x.copy(), x.copy()
            up[i] += step
            dn[i] -= step
            fd = (float(fj(case.gains._replace(**{name: jnp.asarray(up)})))
                  - float(fj(case.gains._replace(**{name: jnp.asarray(dn)})))) / (2 * step)
            g = float(np.asarray(getattr(grad, name))[i])
            assert np.isfinite(g)
            np.testing.assert_allclose(g, fd, rtol=2e-4, atol=1e-9 * float(val) / abs(x[i]), err_msg=f"d/d{name}[{i}]")


def test_gains_short_of_the_phase_margin_target_cost_more_than_inside_it(setup):
    """The default gains of the two joints have phase margins near 21° (the crossover sits in
    the hydraulic resonance); raising ζ (more proportional action, Kp = 2ζω_n·Kd) moves both
    loops inside 45° of phase margin and 6 dB of gain margin. The gain set short of the target
    pays the hinge, the one inside pays (almost) none, and tracking loss plus hinge ranks the
    violating set above the one inside."""
    case, ops, f = setup
    gm = jax.jit(lambda g: smooth_margins.gain_margins_smooth(case.model, g, case.rcfg, ops=ops, f_hz=f)[0])
    short = case.gains
    assert _pm(case, ops, f, short).min() < 45.0
    scale = 1.0
    inside = short
    while scale < 64 and not (_pm(case, ops, f, inside).min() >= 47.0 and np.asarray(gm(inside)).min() >= 7.0):
        scale *= 2.0
        inside = short._replace(zeta=short.zeta * scale)
    assert _pm(case, ops, f, inside).min() >= 45.0 and np.asarray(gm(inside)).min() >= 6.0, scale
    pen = jax.jit(_penalty(case, ops, f))
    track = jax.jit(lambda g: losses.tracking_loss(case.model, g, case.ref, cfg=case.rcfg, weights=losses.LossWeights())[0])
    assert float(pen(inside)) < 0.05 * float(pen(short))
    cost_short, cost_inside = float(track(short) + pen(short)), float(track(inside) + pen(inside))
    assert cost_short > cost_inside, (cost_short, cost_inside)


def test_a_loop_whose_crossover_is_off_the_grid_misses_the_phase_margin_target(setup):
    """Gains so small that |L_j| < 1 over the whole grid: the type-2 loop's gain crossover lies
    below the grid's lowest frequency, where its phase is near −180°. The smooth phase margin
    reads +inf there (no crossover found); the hinge must count it as a phase margin of 0 (the
    full price, softplus(45)·1 per joint), not as met."""
    case, ops, f = setup
    f_high = f[f > 1.0]  # a grid from 1 Hz: the crossover of the tiny gains lies below it
    tiny = case.gains._replace(m_bar=case.gains.m_bar * 1e-3, omega_n=case.gains.omega_n * 0.1)
    pm = _pm(case, ops, f_high, tiny)
    assert np.all(np.isinf(pm)), pm
    pen = float(robust.loop_margin_penalty(case.model, tiny, case.rcfg, ops=ops, f_hz=f_high, pm_target_deg=45.0, gm_target_db=0.0, weight=1.0)[0])
    np.testing.assert_allclose(pen, case.model.n * float(jax.nn.softplus(45.0)), rtol=1e-9)


def test_per_joint_targets_at_the_gains_own_margins_cost_softplus_zero_each(setup):
    """Per-joint targets (the floor 'start': each joint held to its own start margin) set at the
    gains' own smooth margins: every hinge sits at its knee, softplus(0)·width = log 2 each; a
    gain set that loses phase margin on one joint costs more."""
    case, ops, f = setup
    pm, (gm, _) = jax.jit(lambda g: smooth_margins.phase_and_gain_margins_smooth(case.model, g, case.rcfg, ops=ops, f_hz=f))(case.gains)
    assert np.all(np.isfinite(pm)) and np.all(np.isfinite(gm))
    pen = jax.jit(lambda g: robust.loop_margin_penalty(case.model, g, case.rcfg, ops=ops, f_hz=f, pm_target_deg=pm, gm_target_db=gm, weight=1.0)[0])
    np.testing.assert_allclose(float(pen(case.gains)), 2 * case.model.n * np.log(2.0), rtol=1e-9)
    worse = case.gains._replace(m_bar=case.gains.m_bar * jnp.array([0.5, 1.0]))  # less loop gain: less PM on J1
    assert _pm(case, ops, f, worse)[0] < float(pm[0]) - 1.0
    assert float(pen(worse)) > float(pen(case.gains)) + 0.5
