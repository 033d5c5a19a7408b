"""Tuning over the identified posterior: the draws have the identification's covariance (F_c
carries F_s), parameters without information stay within identify's factor 2 or, given the
[montecarlo] prior, follow it around the arm identify started from, the file round-trips from a
config's [arm] params folder, and the guard accepts only stable and better gains."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from hydrojax.arm import default_arm
from tuning import identify as idf
from tuning import posterior
from tuning.plants import get_leaf, set_leaf


@pytest.fixture(scope="module")
def arm():
    return default_arm()


def _result(arm):
    from hydrojax.types import PlantOptions

    unk, _ = idf.unknowns(arm, ("Cd_w", "F_c", "payload"), PlantOptions(friction=True))
    p = len(unk)
    rng = np.random.default_rng(0)
    A = rng.standard_normal((p, p)) * 0.05
    cov = A @ A.T + 1e-4 * np.eye(p)
    std = np.sqrt(np.diag(cov))
    std[3] = np.inf  # Cd_w[J4]: no information
    table = [{"determined": bool(np.isfinite(x))} for x in std]
    return SimpleNamespace(unknowns=unk, theta=np.zeros(p), std=std, cov=cov, table=table), cov


def test_undetermined_draws_follow_the_prior_around_the_start_arm(tmp_path, arm):
    from tuning import plants

    res, _ = _result(arm)
    theta = np.linspace(-0.3, 0.4, len(res.unknowns))  # the identified arm: the start arm times exp(theta)
    res.theta = theta
    ident = arm
    for u, th in zip(res.unknowns, theta):
        for path in idf.PARAMS[u.name][0]:
            leaf = np.array(get_leaf(ident, path), float)
            if u.joint is None:
                leaf = leaf * math.exp(th)
            else:
                leaf[u.joint] *= math.exp(th)
            ident = set_leaf(ident, path, np.asarray(leaf))
    (tmp_path / posterior.FILE).write_text(json.dumps(posterior.to_json(res)))
    post = posterior.load({"arm": {"params": str(tmp_path / "identified.toml")}})
    np.testing.assert_allclose(post.theta, theta)
    spec = plants.parse_spec({"Cd_w": {"dist": "uniform", "low": 3.0, "high": 4.0, "per_joint": True}}, defaults=None)
    N = 2000
    models, _ = posterior.draws(ident, post, N, seed=5, prior=spec)
    free, _ = posterior.draws(ident, post, N, seed=5)
    j = res.unknowns[3].joint  # Cd_w[J4], undetermined: the prior's 3..4 times the START arm's value
    start = float(np.asarray(arm.hyd.Cd_w)[j])
    f = np.asarray(models.hyd.Cd_w)[:, j] / start
    assert f.min() >= 3.0 and f.max() <= 4.0 and f.max() - f.min() > 0.9
    # the same draws as the Monte Carlo sampler's plants of that seed
    import jax
    ref = np.asarray(plants.sample_factors(spec, jax.random.PRNGKey(5), N, n=arm.n)["Cd_w"])[:, j]
    np.testing.assert_allclose(f, ref, rtol=1e-12)
    # without a prior entry (no prior given): log-uniform from the start arm's value to the
    # estimate, a factor 2 beyond each
    g = np.log(np.asarray(free.hyd.Cd_w)[:, j] / float(np.asarray(ident.hyd.Cd_w)[j]))
    lo, hi = min(-theta[3], 0.0) - math.log(2.0), max(-theta[3], 0.0) + math.log(2.0)
    assert g.min() >= lo - 1e-12 and g.max() <= hi + 1e-12 and g.min() < lo + 0.05 and g.max() > hi - 0.05
    # determined parameters keep their posterior draws; F_c has no prior entry here: its own band
    for k, u in enumerate(res.unknowns):
        if k != 3:
            path = idf.PARAMS[u.name][0][0]
            a, b = np.asarray(get_leaf(models, path)), np.asarray(get_leaf(free, path))
            np.testing.assert_array_equal(a if u.joint is None else a[:, u.joint], b if u.joint is None else b[:, u.joint])


def test_draws_have_the_posterior_covariance(tmp_path, arm):
    res, cov = _result(arm)
    (tmp_path / posterior.FILE).write_text(json.dumps(posterior.to_json(res)))
    post = posterior.load({"arm": {"params": str(tmp_path / "identified.toml")}})
    assert post is not None and post.labels == [u.label for u in res.unknowns]
    N = 4000
    models, axes = posterior.draws(arm, post, N, seed=3)
    logs = []
    for u in res.unknowns:
        path = idf.PARAMS[u.name][0][0]
        val = np.asarray(get_leaf(models, path))
        nom = np.asarray(get_leaf(arm, path))
        logs.append(np.log(val[:, u.joint] / nom[u.joint]) if u.joint is not None else np.log(val / nom))
    logs = np.asarray(logs).T  # (N, p)
    fin = np.isfinite(res.std)
    emp = np.cov(logs[:, fin].T)
    ref = cov[np.ix_(fin, fin)]
    assert np.max(np.abs(emp - ref)) < 0.1 * np.max(np.diag(ref)), np.max(np.abs(emp - ref))
    und = logs[:, ~fin]
    assert np.all(np.abs(und) <= math.log(posterior.UNDETERMINED)) and np.std(und) > 0.3
    # F_c draws carry the breakaway F_s with the same factor
    fc, fs = np.asarray(models.nl.F_c), np.asarray(models.nl.F_s)
    np.testing.assert_allclose(fs / fc, np.broadcast_to(np.asarray(arm.nl.F_s) / np.asarray(arm.nl.F_c), fc.shape), rtol=1e-12)
    assert get_leaf(axes, ("hyd", "Cd_w")) == 0 and get_leaf(axes, ("hyd", "beta_e")) is None
    assert posterior.load({"arm": {"params": ""}}) is None
    assert posterior.load({"arm": {"params": str(tmp_path / "sub" / "x.toml")}}) is None


def test_guard_keeps_the_start_gains_unless_stable_and_better():
    def summ(med, div=0.0, worst=None, cycles=0):
        return {"plants": 8, "diverged_fraction": div, "rms": {"3d": {"median": med, "worst": worst}},
                "verdicts": {"tracks": 8 - cycles, "limit cycle": cycles, "diverged": 0}}

    ok, why = posterior.guard({"stable": True}, {"b": summ(1.0), "a": summ(0.8)}, "b", "a")
    assert ok, why
    ok, why = posterior.guard({"stable": False}, {"b": summ(1.0), "a": summ(0.8)}, "b", "a")
    assert not ok and "stability" in why
    ok, why = posterior.guard({"stable": True}, {"b": summ(1.0), "a": summ(1.1)}, "b", "a")
    assert not ok and "not below" in why
    ok, why = posterior.guard({"stable": True}, {"b": summ(1.0), "a": summ(0.5, 0.125)}, "b", "a")
    assert not ok and "diverge" in why
    ok, why = posterior.guard({"stable": True}, {}, "b", "a")
    assert not ok and "no held-out" in why
    # better in the median, but one draw loses its loop: refused
    ok, why = posterior.guard({"stable": True}, {"b": summ(1.0, worst=2.0), "a": summ(0.5, worst=9.0)}, "b", "a")
    assert not ok and "worst" in why
    ok, why = posterior.guard({"stable": True}, {"b": summ(1.0, worst=2.0), "a": summ(0.5, worst=1.9)}, "b", "a")
    assert ok and "worst" in why
    ok, why = posterior.guard({"stable": True}, {"b": summ(1.0, cycles=1), "a": summ(0.5, cycles=2)}, "b", "a")
    assert not ok and "limit cycle" in why


def test_identify_config_carries_the_montecarlo_prior(tmp_path):
    """identify's DIR/config.toml reads back as a config whose [montecarlo] params are those of
    the config identify ran with (the prior tune draws the undetermined parameters from), and
    its [arm] params is DIR/identified.toml; a config without its own prior adds none."""
    from experiments.commands.identify import identified_config
    from experiments.runtime import config
    from experiments.runtime.toml_writer import write_toml

    prior = {"hysteresis": {"dist": "uniform", "low": 0.5, "high": 3.0, "per_joint": True}}
    (tmp_path / "run.toml").write_text('[montecarlo.params]\nhysteresis = {dist = "uniform", low = 0.5, high = 3.0, '
                                       'per_joint = true}\n')
    cfg = config.load(str(tmp_path / "run.toml"))
    write_toml(tmp_path / "config.toml", identified_config(cfg, tmp_path, 123.0))
    back = config.load(str(tmp_path / "config.toml"))
    assert back["montecarlo"]["params"] == cfg["montecarlo"]["params"]
    assert back["montecarlo"]["params"]["hysteresis"]["high"] == prior["hysteresis"]["high"]
    assert back["arm"]["params"] == str((tmp_path / "identified.toml").resolve()) and back["arm"]["payload"] == 123.0
    assert "montecarlo" not in identified_config(config.load(), tmp_path, 1.0)
