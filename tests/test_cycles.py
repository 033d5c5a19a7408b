"""A limit cycle is not a divergence: the cycle accumulator (``hydrojax.analysis.metrics``) on synthetic
joint errors of known amplitude, frequency and growth, and the valve driver's dither."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax import plant
from hydrojax.analysis import metrics
from hydrojax.rollout import RolloutConfig
from hydrojax.types import PlantOptions

L = 1e-3
RES = 2.4e-5  # [rad] one encoder count
THR = metrics.CYCLE_COUNTS * RES


def _verdict(e, diverged=False, by=None, e_guard=0.2):
    e = jnp.asarray(e)
    thr = jnp.full(e.shape[1], THR)
    st = metrics._cycles_of(thr, e, L)
    return metrics.cycle_verdict(st, e.shape[0], L, threshold=thr, diverged=diverged, diverged_by=by, e_guard=e_guard)


def _t(seconds):
    return np.arange(int(seconds / L)) * L


def test_bounded_sine_is_a_limit_cycle_with_its_amplitude_and_frequency():
    t = _t(30.0)
    e = np.stack([40 * RES * np.sin(2 * np.pi * 0.55 * t), 1e-6 * np.sin(2 * np.pi * 0.01 * t)], axis=1)
    v = _verdict(e)
    assert v["verdict"] == "limit cycle" and list(v["joints"]) == ["J1"], v
    c = v["joints"]["J1"]
    np.testing.assert_allclose(c["amplitude"], 40 * RES, rtol=0.03)
    np.testing.assert_allclose(c["frequency_hz"], 0.55, rtol=0.05)
    np.testing.assert_allclose(c["amplitude_counts"], 40, rtol=0.03)
    assert 0.9 < c["growth"] < 1.1


def test_a_large_bounded_cycle_is_not_a_divergence():
    """60 mrad at 0.4 Hz (past the old 20 mrad guard) that stopped growing: still a limit cycle."""
    t = _t(30.0)
    e = (0.06 * np.sin(2 * np.pi * 0.4 * t) * np.minimum(t / 5.0, 1.0))[:, None]
    v = _verdict(e)
    assert v["verdict"] == "limit cycle", v


def test_growing_oscillation_is_a_divergence():
    t = _t(30.0)


    e = 1e-3 * np.exp(t / 6.0) * np.sin(2 * np.pi * 0.5 * t)
    v = _verdict(e[:, None])
    assert v["verdict"] == "diverged" and "growing" in v["reason"], v


def test_tracking_noise_and_slow_drift_track():
    """Quantisation-sized jitter (±2 counts) on a slow tracking error (period 72 s): no cycle."""
    t = _t(30.0)
    rng = np.random.default_rng(0)
    e = 3e-4 * np.sin(2 * np.pi * t / 72.0) + RES * rng.integers(-2, 3, t.size)
    v = _verdict(e[:, None])
    assert v["verdict"] == "tracks", v


def test_a_guard_is_a_divergence():
    v = _verdict(np.zeros((3000, 1)), diverged=True, by="pressure on J1")
    assert v["verdict"] == "diverged" and "pressure" in v["reason"]


@pytest.mark.parametrize("waveform,phase,expect", [
    ("sine", 0.25, 1.0), ("sine", 0.75, -1.0), ("square", 0.1, 1.0), ("square", 0.6, -1.0),
    ("triangle", 0.125, 0.5), ("triangle", 0.5, 0.0), ("triangle", 0.75, -1.0)])
def test_dither_waveforms(waveform, phase, expect):
    opts = PlantOptions(dither_mA=0.4, dither_hz=200.0, dither_waveform=waveform)
    np.testing.assert_allclose(float(plant.dither(opts, phase)), 0.4 * expect, atol=1e-12)


def test_dither_is_refused_above_the_substeps_nyquist_frequency():
    with pytest.raises(ValueError, match="Nyquist"):
        RolloutConfig(plant=PlantOptions(dither_mA=0.5, dither_hz=600.0, substeps=1))
    RolloutConfig(plant=PlantOptions(dither_mA=0.5, dither_hz=600.0, substeps=4))  # 2 kHz Nyquist
    with pytest.raises(ValueError, match="dither_hz"):
        PlantOptions(dither_mA=0.5)


def test_dither_carries_a_small_command_through_the_threshold():
    """A valve with 1 % hysteresis and 0.2 % threshold, at rest in the middle of its loop, commanded
    0.004 mA (below the 0.01 mA half-threshold that moves it from there): without dither its
    output holds; with a 0.3 mA dither at 250 Hz (the
    valve map at every substep) its output, averaged over the dither periods, follows the
    command to within 10 % of it."""
    from hydrojax.arm import default_arm

    model = default_arm()
    nl = dataclasses.replace(model.nl, hysteresis=jnp.full(model.n, 0.1), threshold=jnp.full(model.n, 0.02),
                             smooth_u=jnp.full(model.n, 1e-4))
    model = dataclasses.replace(model, nl=nl)
    S = 20

    def run(opts, u):
        mem = plant.valve_memory(opts, jnp.zeros(model.n))
        dt = L / S

        def sub(m, i):
            x, m = plant.valve_input(model, opts, u + plant.dither(opts, i * dt * opts.dither_hz), hys=m)
            return m, x / model.hyd.K_v

        return np.asarray(jax.lax.scan(sub, mem, jnp.arange(400 * S, dtype=jnp.float64))[1])

    u = jnp.full(model.n, 0.004)
    plain = run(PlantOptions(hysteresis=True, substeps=S), u)
    dithered = run(PlantOptions(hysteresis=True, substeps=S, dither_mA=0.3, dither_hz=250.0), u)
    assert np.max(np.abs(plain)) == 0.0
    period = int(S / (250.0 * L))  # substeps per dither period
    mean = dithered[-40 * period:].mean(axis=0)
    np.testing.assert_allclose(mean, 0.004, rtol=0.1)
