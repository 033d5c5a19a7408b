"""Valve limit cycles by harmonic balance (``hydrojax.analysis.hunting``): the valve's describing function
against the play's closed form, and the predicted cycle against a simulation of the full loop."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.analysis import hunting, stability
from hydrojax.arm import default_arm, default_gains
from hydrojax.rollout import RolloutConfig, rollout_jit
from hydrojax.types import PlantOptions

from cases import q_nominal


def test_valve_describing_function_is_the_plays_closed_form():
    """The rollout's own valve map (play on, corners 1e-4 mA) sampled on a sinusoid around a
    bias: its fundamental equals the ideal play's closed-form describing function (the play is
    shift-invariant, so the bias does not matter); a linear valve gives 1."""
    model = default_arm()
    # hysteresis = threshold = 0.6 mA: every play of the operator has half-width 0.3 mA (one play)
    nl = dataclasses.replace(model.nl, hysteresis=jnp.full(model.n, 0.6), threshold=jnp.full(model.n, 0.6),
                             smooth_u=jnp.full(model.n, 1e-4))
    model = dataclasses.replace(model, nl=nl)
    a = np.array([0.2, 0.31, 0.45, 0.6, 1.2, 3.0])  # [mA]; 0.2 < r: the output does not move
    N = np.asarray(hunting.valve_describing_function(model, PlantOptions(hysteresis=True), jnp.full(model.n, 0.7),
                                                     jnp.asarray(a)))
    np.testing.assert_allclose(N[:, 2], hunting.play_describing_function(a / 0.3), atol=2e-3)
    lin = np.asarray(hunting.valve_describing_function(model, PlantOptions(), jnp.zeros(model.n), jnp.asarray(a)))
    np.testing.assert_allclose(lin, 1.0, atol=1e-12)
    # the closed form itself at two known points: a = 2r gives 1/2 − j/π; a ≫ r tends to 1
    np.testing.assert_allclose(hunting.play_describing_function([2.0]), [0.5 - 1j / np.pi], atol=1e-12)
    assert abs(hunting.play_describing_function([1e6])[0] - 1.0) < 1e-5


@pytest.fixture(scope="module")
def at_rest():
    model = default_arm()
    cfg = RolloutConfig(plant=PlantOptions(hysteresis=True, quantise=False, encoder_noise=False))
    return model, default_gains(model.n), cfg, jnp.broadcast_to(q_nominal(), (20_001, model.n))


@pytest.mark.parametrize("joint,r", [(3, 0.3), (0, 0.15)])
@pytest.mark.slow
def test_predicted_cycle_is_the_simulated_one(at_rest, joint, r):
    """The default gains at rest, one joint's valve a single play of half-width r (hysteresis =
    threshold = 2r; J4 at 0.3 mA, J1 at 0.15 mA), kicked by 20 encoder counts: the loop hunts. The harmonic-balance prediction gives
    the simulated cycle's frequency within 10 % and its amplitude within a factor 1.5 (measured
    1.14-1.3x: the describing function neglects the harmonics)."""
    model, gains, cfg, q_d = at_rest
    hyst = np.zeros(model.n)
    hyst[joint] = 2 * r
    model = dataclasses.replace(model, nl=dataclasses.replace(model.nl, hysteresis=jnp.asarray(hyst),
                                                              threshold=jnp.asarray(hyst), smooth_u=jnp.full(model.n, 0.05)))
    res = float(model.nl.encoder_res[joint])
    kicked = q_d.at[1000:1100, joint].add(20 * res)
    tr = rollout_jit(model, gains, kicked, cfg)
    e = np.asarray((tr.q - kicked[1:])[-8000:, joint]) / res  # the last 8 s [counts]
    amp = (e.max() - e.min()) / 2
    crossings = np.flatnonzero(np.diff(np.sign(e - e.mean())) != 0)
    freq = (len(crossings) - 1) / 2 / ((crossings[-1] - crossings[0]) * cfg.L)
    assert amp > 20, f"no cycle in the simulation (amplitude {amp:.1f} counts)"
    ops = stability.operating_points(model, q_d[:3], cfg, n_points=1)
    pred = hunting.hunting(model, gains, cfg, ops)
    cyc = pred[f"J{joint + 1}"]
    assert cyc is not None, pred
    assert abs(cyc["frequency_hz"] / freq - 1) < 0.10, (cyc, freq)
    assert 1 / 1.5 < cyc["amplitude_counts"] / amp < 1.5, (cyc, amp)
    others = [k for k, v in pred.items() if v is not None and k != f"J{joint + 1}"]
    assert others == [], f"joints without play predicted to hunt: {others}"


@pytest.mark.slow
def test_loop_assembly_is_the_certificates_map(at_rest):
    """The rank-one assembly of the loop from the Jacobian blocks, valve slope 1, is the one-period
    map that the certificate linearises (``stability.jacobian``), to rounding."""
    model, gains, cfg, q_d = at_rest
    ops = stability.operating_points(model, q_d[:3], cfg, n_points=1)
    Jc, Jp = stability._blocks_jit(model, gains, cfg, ops)
    A, BC = hunting._loop_parts(np.asarray(Jc[0]), np.asarray(Jp[0]), model.n)
    A_ref = np.asarray(stability.jacobian(model, gains, cfg, jax.tree.map(lambda x: x[0], ops)))
    np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-12 * np.abs(A_ref).max())


@pytest.mark.slow
def test_no_valve_nonlinearity_no_cycle(at_rest):
    model, gains, cfg, q_d = at_rest
    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, hysteresis=False))
    ops = stability.operating_points(model, q_d[:3], cfg, n_points=1)
    assert all(v is None for v in hunting.hunting(model, gains, cfg, ops).values())


@pytest.mark.slow
def test_stability_command_reports_the_valve_cycles(tmp_path, capsys):
    """``hydrojax stability`` predicts the cycles with the arm's own play and dead zone on (they
    are off in the nominal plant it linearises) and writes them to stability.json."""
    import json

    from experiments.commands import cli

    assert cli.main(["stability", "--points", "4", "--no-margins", "--hunting-points", "1",
                     "--out", str(tmp_path)]) == 0
    assert "valve hunting (hysteresis 0.1 mA, threshold 0.02 mA, dead band ±0.02 mA" in capsys.readouterr().out
    rep = json.loads((tmp_path / "stability.json").read_text())
    cycles = rep["hunting"]["joints"]
    assert len(cycles) == 6 and cycles["j1_base_yaw"]["frequency_hz"] > 0
