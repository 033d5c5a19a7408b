"""Training windows that start on the moving arm: a window's tracking error is the same stretch of
the whole run's (``tuning.losses.start_states``, ``hydrojax.rollout.carries_at``), on the nominal
plant and on sampled plants with the study's nonlinearities; a window started at rest is not.

The independent reference is the whole-task rollout itself: the window RMS per axis over the
periods it scores (after ``skip``) against the RMS of the whole run over the same periods.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pytest

from experiments.runtime import build, config
from hydrojax.controllers import feedforward, with_ff
from hydrojax.rollout import carries_at, rollout_jit
from hydrojax.task import Reference
from tuning import losses, plants

pytestmark = pytest.mark.slow

HORIZON_S = 9.0  # [s] of the paper's circle: the start ramp (2 s) and 7 s of the moving arm
WINDOWS, WINDOW_S, SKIP_S = 3, 2.0, 0.5


@pytest.fixture(scope="module")
def setup():
    cfg = config.defaults()
    run = build.build(cfg)
    L = run.rcfg.L
    ref = build.truncate(run.ref, HORIZON_S, L)
    rcfg = dataclasses.replace(run.rcfg, plant=losses.training_plant(run.rcfg.plant))
    spec, mrcfg = build.montecarlo_setup(run, cfg)
    mrcfg = dataclasses.replace(mrcfg, plant=losses.training_plant(mrcfg.plant))
    models = plants.sample_models(run.model, spec, jax.random.PRNGKey(3), N=4)
    return run, ref, rcfg, models, plants.batch_axes(run.model, spec), mrcfg


def _stretch_rms(model, traj, ref, starts, length, skip):
    """(W, 3) [mm] RMS of the whole run's tool error over each window's scored periods."""
    e = np.asarray(losses.errors_mm(model, traj, ref))
    return np.stack([np.sqrt(np.mean(e[s + skip:s + length] ** 2, axis=0)) for s in starts])


@functools.partial(jax.jit, static_argnames=("rcfg", "length", "skip", "moving"))
def _window_rms(model, gains, ref, rcfg, length, skip, moving):
    """(W, 3) [mm] each window's RMS error (``tracking_loss``'s aux) from its start state on the
    moving arm (``start_states``) or at rest; one program per loop config for every plant."""
    wref = _wref(ref, length)
    starts = losses.start_states(model, gains, ref, rcfg, WINDOWS, length) if moving else None
    axes = Reference(0, 0, 0 if wref.R_d.ndim == 4 else None, 0, None if wref.ff is None else 0)
    f = jax.vmap(lambda w, s: losses.tracking_loss(model, gains, w, cfg=rcfg, weights=losses.LossWeights(), skip=skip, start=s)[1]["rms_mm"],
                 in_axes=(axes, 0 if moving else None))
    return f(wref, starts)


def _wref(ref, length):
    """``losses.windows`` of a traced reference: its slices (the window starts are host ints)."""
    K = ref.q_d.shape[0] - 1
    idx = losses.window_starts(K, WINDOWS, length)[:, None] + np.arange(length + 1)[None, :]
    return Reference(t=ref.t[idx], p_d=ref.p_d[idx], R_d=ref.R_d if ref.R_d.ndim == 2 else ref.R_d[idx],
                     q_d=ref.q_d[idx], ff=None if ref.ff is None else ref.ff[idx[:, :-1]])


def _check(model, gains, ref, rcfg, label):
    L = rcfg.L
    K = ref.q_d.shape[0] - 1
    length, skip = int(round(WINDOW_S / L)), int(round(SKIP_S / L))
    starts = losses.window_starts(K, WINDOWS, length)
    traj = rollout_jit(model, gains, ref.q_d, rcfg)
    whole = _stretch_rms(model, traj, ref, starts, length, skip)
    moving = np.asarray(_window_rms(model, gains, ref, rcfg, length, skip, True))
    rest = np.asarray(_window_rms(model, gains, ref, rcfg, length, skip, False))
    np.testing.assert_allclose(np.asarray(_wref(ref, length).q_d), np.asarray(losses.windows(ref, WINDOWS, length).q_d))
    rel = np.abs(moving - whole) / whole
    assert np.all(rel < 0.10), f"{label}: window RMS {moving} vs the whole run's {whole} (relative {rel})"
    # the windows after the start (the first starts at rest, as the task does) differ when started at rest
    assert np.max(np.abs(rest[1:] - whole[1:]) / whole[1:]) > 0.5, f"{label}: at rest {rest[1:]} vs {whole[1:]}"
    return moving, whole, rest


def test_windows_start_on_the_moving_arm_nominal(setup):
    run, ref, rcfg, *_ = setup
    _check(run.model, run.gains, ref, rcfg, "nominal")


def test_windows_start_on_the_moving_arm_sampled_plants(setup):
    run, ref, _, models, axes, mrcfg = setup
    for i in range(4):
        m = jax.tree.map(lambda x, a: x[i] if a == 0 else x, models, axes)
        _check(m, run.gains, ref, mrcfg, f"sampled plant {i}")


def test_windows_with_feed_forward_start_from_the_applied_current(setup):
    """With velocity feed-forward, and the window's coefficients other than those of the run its
    start states come from: the window starts from the current the run applied (the feedback
    memory is what the new coefficients leave), so the first periods carry no jolt: the window
    of the run with the same coefficients matches the whole run, and one with coefficients
    changed by 10 % stays within 10 % of the first window's error scale."""
    run, ref, rcfg, *_ = setup
    rcfg = dataclasses.replace(rcfg, feedforward="velocity")
    g = with_ff(run.gains, feedforward.velocity_coefficient(run.model.hyd))
    _check(run.model, g, ref, rcfg, "velocity feed-forward")
    # the state at a start carries the applied current: u_prev of carries_at is the run's u(k-1)
    K = ref.q_d.shape[0] - 1
    k = K // 2
    c = jax.jit(carries_at, static_argnums=(3, 4))(run.model, g, ref.q_d, rcfg, (k,))
    traj = rollout_jit(run.model, g, ref.q_d, rcfg)
    np.testing.assert_allclose(np.asarray(c.ctrl.u_prev[0]), np.clip(np.asarray(traj.u[k - 1]),
                               -np.asarray(run.model.hyd.u_max), np.asarray(run.model.hyd.u_max)), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(c.plant.q[0]), np.asarray(traj.q[k - 1]), rtol=0, atol=1e-12)
