"""The batch of sampled plants (tuning/plants.py): plant i of a batch, and the one chunked,
interruptible map over plants against the same function computed on every plant by numpy."""

from __future__ import annotations

import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import interrupt, plants

N = 7  # plants: not a multiple of the chunks below, so the last chunk is padded
AXES = {"a": 0, "b": None}


def _batch():
    rng = np.random.default_rng(0)
    return {"a": rng.standard_normal((N, 3)), "b": rng.standard_normal(3)}, rng.standard_normal(N)


# one plant: y = (a · b) c + k, with a per plant, b unbatched, c shared and k a per-plant array
_fn = jax.jit(jax.vmap(lambda m, c, k: (m["a"] @ m["b"]) * c + k, in_axes=(AXES, None, 0)))


def _numpy(models, c, k):
    return models["a"] @ models["b"] * c + k


@pytest.mark.parametrize("chunk", [1, 3, 7, 100])
def test_map_equals_every_plant_by_numpy(chunk):
    models, k = _batch()
    got = plants.map_plants(_fn, models, AXES, k, chunk=chunk, shared=(2.5,))
    np.testing.assert_allclose(got.out, _numpy(models, 2.5, k), rtol=1e-12, err_msg=f"chunk {chunk}")
    assert got.out.shape == (N,) and got.done == N and not got.interrupted
    assert got.chunk == min(chunk, N), "the chunk is capped at N (no call computes padding alone)"


def test_plant_at_and_n_plants_read_the_batch():
    models, _ = _batch()
    assert plants.n_plants(models, AXES) == N
    one = plants.plant_at(models, AXES, 4)
    np.testing.assert_array_equal(one["a"], models["a"][4])
    np.testing.assert_array_equal(one["b"], models["b"])


def test_every_leaf_batched_with_axes_zero():
    """``axes = 0`` batches every leaf of a pytree (identification's windows)."""
    models, k = _batch()
    tree = (models["a"], k)
    fn = jax.jit(jax.vmap(lambda t: jnp.sum(t[0]) + t[1]))
    got = plants.map_plants(fn, tree, 0, chunk=3)
    np.testing.assert_allclose(got.out, models["a"].sum(axis=1) + k, rtol=1e-12)


def test_mismatched_or_missing_batch_is_refused():
    models, k = _batch()
    with pytest.raises(ValueError, match="one leading size"):
        plants.map_plants(_fn, models, AXES, k[:5], chunk=3, shared=(1.0,))
    with pytest.raises(ValueError, match="one leading size"):
        plants.map_plants(_fn, models, {"a": None, "b": None}, chunk=3, shared=(1.0,))


def test_ctrl_c_keeps_the_finished_chunks_only_when_interruptible():
    models, k = _batch()
    want = _numpy(models, 1.0, k)

    def ctrl_c(done, total, dt):
        if done == 3:  # one Ctrl-C, after the first chunk (a second one raises wherever it lands)
            os.kill(os.getpid(), signal.SIGINT)

    with interrupt.watching():
        got = plants.map_plants(_fn, models, AXES, k, chunk=3, shared=(1.0,), interruptible=True, progress=ctrl_c)
    assert got.interrupted and got.done == 3, "stopped after the first chunk"
    np.testing.assert_allclose(got.out, want[:3], rtol=1e-12)
    with interrupt.watching():  # not interruptible: every plant, the Ctrl-C left to the caller
        got = plants.map_plants(_fn, models, AXES, k, chunk=3, shared=(1.0,), progress=ctrl_c)
        assert interrupt.requested()
    assert not got.interrupted and got.done == N
    np.testing.assert_allclose(got.out, want, rtol=1e-12)


def test_sample_is_sample_models_with_its_axes_and_noise_keys():
    """``plants.sample`` gives the plants of ``sample_models``, their factors (plant i's leaf is
    its factor times the nominal one), ``batch_axes`` and ``plant_keys`` of the noise key."""
    from experiments.runtime import build
    from experiments.runtime import config as config_mod

    model = build.make_model(config_mod.load(None))
    spec = plants.parse_spec({})
    key, noise = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    s = plants.sample(model, spec, key, N=5, noise_key=noise)
    ref = plants.sample_models(model, spec, key, N=5)
    for a, b in zip(jax.tree.leaves(s.models), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree.structure(s.axes) == jax.tree.structure(plants.batch_axes(model, spec))
    np.testing.assert_array_equal(np.asarray(s.keys), np.asarray(plants.plant_keys(noise, 5)))
    np.testing.assert_array_equal(np.asarray(plants.sample(model, spec, key, N=5).keys),
                                  np.asarray(plants.plant_keys(key, 5)))
    beta = np.asarray(plants.get_leaf(s.models, ("hyd", "beta_e")))  # per joint: (N, n) factors
    np.testing.assert_allclose(beta, np.asarray(s.factors["beta_e"]) * np.asarray(model.hyd.beta_e), rtol=1e-15)
