"""The control period's numbers held fixed while its program is rewritten for speed.

``tests/data/circle_reference.npz`` holds, for two plants (the paper's ideal plant and every
nonlinearity on: spool lag, relief, directional efficiency, encoder quantisation and noise, dead
zone, hysteresis, sticking friction), the inputs (model leaves, gains, joint references, loop
options) and the float64 trajectory of the first 1 200 periods of the circle as the rollout
computed them before the period was restructured (``python tests/test_period_regression.py
--write`` at that commit wrote it; rewrite it only from a commit whose period is trusted). A
faster period must give the same trajectory to 1e-12 (relative to each quantity's scale).

The reference predates the valve's null leakage (``hydraulics.null_leakage``, K_c0 = K_c − C_tm):
its plants are replayed with K_c = C_tm, which switches the leakage term off exactly, so the
trajectory checks the period's program on the physics it was written with; the null leakage has
its own tests against closed forms and finite differences (tests/test_hydraulics.py).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import jax
import numpy as np
import pytest

DATA = pathlib.Path(__file__).resolve().parent / "data" / "circle_reference.npz"
PLANTS = {
    "ideal": {"spool_lag": False, "relief": False, "directional_eta": False, "quantise": False, "encoder_noise": False},
    "nonlinear": {"spool_lag": True, "relief": True, "directional_eta": True, "quantise": True, "encoder_noise": True,
                  "dead_zone": True, "hysteresis": True, "friction": True},
}
FIELDS = ("q", "v", "P_L", "u")
PERIODS = 1200
RTOL = 1e-12  # [-] of each field's largest magnitude over the run


def _inputs(plant: str):
    """(model, gains, q_d, rcfg) of the circle's first PERIODS periods on ``plant`` (built from the
    configuration, for --write)."""
    from experiments.runtime import build, config
    from hydrojax.task import revolutions_for

    run = build.build(config.load(overrides={"task": {"revolutions": revolutions_for(0.3)}, "plant": PLANTS[plant]}))
    return run.model, run.gains, run.ref.q_d[: PERIODS + 1], run.rcfg


def write():
    from hydrojax.rollout import rollout_jit

    out = {}
    for plant in PLANTS:
        model, gains, q_d, rcfg = _inputs(plant)
        traj = rollout_jit(model, gains, q_d, rcfg)
        assert not bool(traj.diverged), plant
        for i, leaf in enumerate(jax.tree.leaves(model)):
            out[f"{plant}/model/{i}"] = np.asarray(leaf)
        for k in ("m_bar", "zeta", "omega_n"):
            out[f"{plant}/gains/{k}"] = np.asarray(getattr(gains, k))
        out[f"{plant}/q_d"] = np.asarray(q_d)
        cfg = dataclasses.asdict(rcfg)
        out[f"{plant}/rcfg"] = np.asarray(json.dumps(cfg))
        for f in FIELDS:
            out[f"{plant}/{f}"] = np.asarray(getattr(traj, f))
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **out)


def _load(z, plant: str):
    from experiments.runtime import build, config
    from hydrojax.controllers import Gains
    from hydrojax.rollout import RolloutConfig
    from hydrojax.types import PlantOptions

    shape = build.make_model(config.load())  # the pytree structure; every leaf comes from the file
    leaves, tree = jax.tree.flatten(shape)
    model = jax.tree.unflatten(tree, [z[f"{plant}/model/{i}"] for i in range(len(leaves))])
    model = model.replace(hyd=model.hyd.replace(K_c=model.hyd.C_tm))  # no null leakage, as when it was written
    gains = Gains(*(z[f"{plant}/gains/{k}"] for k in ("m_bar", "zeta", "omega_n")))
    cfg = json.loads(str(z[f"{plant}/rcfg"]))
    rcfg = RolloutConfig(**{**cfg, "plant": PlantOptions(**cfg["plant"])})
    return model, gains, z[f"{plant}/q_d"], rcfg


@pytest.mark.parametrize("plant", list(PLANTS))
def test_rollout_equals_the_reference_trajectory(plant):
    from hydrojax.rollout import rollout_jit

    z = np.load(DATA, allow_pickle=False)
    model, gains, q_d, rcfg = _load(z, plant)
    traj = rollout_jit(model, gains, q_d, rcfg)
    assert not bool(traj.diverged)
    for f in FIELDS:
        ref, got = z[f"{plant}/{f}"], np.asarray(getattr(traj, f))
        assert got.shape == ref.shape, f
        err = np.max(np.abs(got - ref)) / np.max(np.abs(ref))
        assert err < RTOL, f"{plant} plant: {f} differs from the reference trajectory by {err:.2e} of its scale"
    # the reference is no constant: the arm tracks a moving reference over the run
    assert np.ptp(z[f"{plant}/q"], axis=0).max() > 1e-3


if __name__ == "__main__" and "--write" in sys.argv:
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
    jax.config.update("jax_enable_x64", True)
    write()
    print(f"wrote {DATA}")
