"""Tuning on what was identified: plants drawn from the identification's posterior, and the guard
that keeps the start gains unless the tuned ones are certified stable and better on those draws.

``hydrojax identify`` writes DIR/posterior.json beside DIR/identified.toml: per unknown its label,
parameter, joint and log-factor estimate, and the covariance of the log-factors (the window-
robust one of ``tuning.identify``). A config whose [arm] params is such an identified.toml
(``load``) is tuned over ``draws``: the identified arm with every identified parameter scaled by
exp(δ), δ ~ N(0, Cov) over the determined parameters (a Laplace approximation of the posterior,
the eigen-clipped covariance's square root). An undetermined parameter (identify's interval wider
than ``UNDETERMINED`` on a side, or no information) is one the log did not inform, so its
posterior is its prior: given the config's [montecarlo] table (``prior``), its draw is that
table's draw for the parameter (``PRIOR``: the Monte Carlo name of each identified one) around
the arm identify started from (the identified value over exp(θ)), not a band around an estimate
the data did not pin (a dead band or hysteresis fitted to its bound, say); without a prior entry
for it (viscous friction, say), log-uniform from the start arm's value to the estimate and a
factor ``UNDETERMINED`` beyond each (±log ``UNDETERMINED`` around the estimate when θ is not known). These draws replace the [montecarlo] prior in the
robust objective and in the held-out check; the parameters identify does not fit (volumes,
encoder noise) stay at the identified arm's values.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from tuning.plants import get_leaf, set_leaf

UNDETERMINED = 2.0  # factor of the uniform draw of a parameter without information (identify's flag_factor)
FILE = "posterior.json"
# identified parameter -> its [montecarlo] entry (tuning.plants.PARAMS): the prior of an undetermined one
PRIOR = {"beta_e": "beta_e", "C_tm": "C_tm", "Cd_w": "Cd_w", "F_c": "friction", "dead_zone": "dead_zone",
         "hysteresis": "hysteresis", "threshold": "threshold", "hyd.P_s": "P_s", "payload": "payload"}


class Posterior(NamedTuple):
    """labels (p,); parameters (p,) names of ``tuning.identify.PARAMS`` or Model leaves; joints (p,)
    int or None; cov (p, p) covariance of the log-factors (rows and columns of the undetermined
    parameters: 0); finite (p,) bool: determined (drawn from cov); source: the file; theta (p,)
    the identified log-factors on the arm identify started from (None: not known, no prior draws)."""

    labels: list
    parameters: list
    joints: list
    cov: np.ndarray
    finite: np.ndarray
    source: str
    theta: np.ndarray | None = None


def to_json(result) -> dict:
    """The posterior.json content of a ``tuning.identify.Result`` (its ``cov``, ``std``)."""
    if result.cov is None:
        raise ValueError("the identification result has no covariance")
    # the determined parameters (interval within identify's factor on either side) drawn from the
    # covariance; the others, whose variance may be finite but huge, uniformly within that factor
    finite = np.isfinite(result.std) & np.asarray([bool(r["determined"]) for r in result.table])
    cov = np.where(np.outer(finite, finite), np.nan_to_num(result.cov, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    return {"labels": [u.label for u in result.unknowns], "parameters": [u.name for u in result.unknowns],
            "joints": [u.joint for u in result.unknowns], "theta": np.asarray(result.theta).tolist(),
            "finite": finite.tolist(), "cov_log": cov.tolist(),
            "note": "log-factor covariance of the identified parameters around the identified arm (identified.toml)"}


def load(cfg: dict) -> Posterior | None:
    """The posterior beside the config's [arm] params file (``FILE``), or None when there is none
    (a config that does not come from ``hydrojax identify``). ValueError when the file is unreadable."""
    params = cfg["arm"]["params"]
    if not params:
        return None
    path = Path(params).parent / FILE
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        cov = np.asarray(d["cov_log"], float)
        finite = np.asarray(d["finite"], bool)
        labels = list(d["labels"])
        theta = np.asarray(d["theta"], float) if "theta" in d else None
        if cov.shape != (len(labels), len(labels)) or finite.shape != (len(labels),) or (
                theta is not None and theta.shape != (len(labels),)):
            raise ValueError("shapes of labels, finite, theta and cov_log disagree")
        if not np.all(np.isfinite(cov)) or (theta is not None and not np.all(np.isfinite(theta))):
            raise ValueError("cov_log or theta has values that are not finite numbers")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a posterior written by hydrojax identify ({err})") from None
    return Posterior(labels, list(d["parameters"]), list(d["joints"]), cov, finite, str(path), theta)


def _paths(model, name):
    from tuning.identify import _param_entry

    return _param_entry(name, model)[0]


def prior_factors(model, post: Posterior, prior, *, N: int, seed: int) -> np.ndarray:
    """(N, p) factors on the identified arm ``model`` that put each parameter at a draw of its
    ``prior`` entry (a ``tuning.plants.Spec``; ``PRIOR`` names the entry) around the arm identify
    started from (the identified value over exp(θ)); NaN columns for a parameter with no entry,
    a "none" one, or no θ in ``post``. Reproducible from ``seed`` (the Monte Carlo sampler's
    draws of plants 0..N−1 of that seed)."""
    import jax

    from tuning import plants

    out = np.full((N, len(post.labels)), np.nan)
    if prior is None or post.theta is None:
        return out
    drawn = plants.sample_factors(prior, jax.random.PRNGKey(seed), N, n=model.n)
    for i, (name, j) in enumerate(zip(post.parameters, post.joints)):
        entry = PRIOR.get(name)
        if entry not in drawn:
            continue
        f = np.asarray(drawn[entry], float)
        f = f[:, j] if f.ndim == 2 and j is not None else f
        if f.ndim != 1:  # a per-joint draw for a parameter identified for the whole arm: no one column
            continue
        if plants.PARAMS[entry][2]:  # absolute (payload [kg]): the draw over the identified value
            value = float(np.asarray(get_leaf(model, _paths(model, name)[0])).reshape(-1)[0 if j is None else j])
            if value > 0:
                out[:, i] = f / value
        else:
            out[:, i] = f * math.exp(-post.theta[i])
    return out


def draws(model, post: Posterior, N: int, seed: int, *, prior=None):
    """(models, axes): N plants around ``model`` (the identified arm) from the posterior (module
    doc: the undetermined parameters from ``prior``, a ``tuning.plants.Spec`` of the config's
    [montecarlo] table, where it has their entry), as ``tuning.plants.sample_models`` gives a
    batch: the drawn leaves with a leading axis N, and the vmap ``in_axes`` (0 on those leaves,
    None elsewhere). Reproducible from ``seed``."""
    import jax

    rng = np.random.default_rng(seed)
    p = len(post.labels)
    lam, V = np.linalg.eigh(0.5 * (post.cov + post.cov.T))
    A = V * np.sqrt(np.clip(lam, 0.0, None))  # Cov = A Aᵀ (negative round-off clipped)
    delta = rng.standard_normal((N, p)) @ A.T
    # without a prior entry: log-uniform over the values the log could not decide between, from the
    # start arm's to the estimate, a factor UNDETERMINED beyond each (an estimate the data did not
    # pin may have run to its bound, a viscous friction at 20 times its nominal value, say)
    th = np.zeros(p) if post.theta is None else np.asarray(post.theta, float)
    wide = rng.uniform(np.minimum(-th, 0.0) - math.log(UNDETERMINED), np.maximum(-th, 0.0) + math.log(UNDETERMINED), (N, p))
    fac = np.exp(np.where(post.finite, delta, wide))
    from_prior = prior_factors(model, post, prior, N=N, seed=seed)
    fac = np.where(~post.finite & np.all(np.isfinite(from_prior), axis=0), from_prior, fac)
    axes = jax.tree.map(lambda _: None, model)
    factors = {}  # path -> (N,) + leaf shape factors
    for i, (name, j) in enumerate(zip(post.parameters, post.joints)):
        for path in _paths(model, name):
            leaf = np.asarray(get_leaf(model, path))
            f = factors.setdefault(path, np.ones((N,) + leaf.shape))
            if j is None:
                f *= fac[:, i].reshape((N,) + (1,) * leaf.ndim)
            else:
                f[:, j] *= fac[:, i]
    for path, f in factors.items():
        leaf = get_leaf(model, path)
        model = set_leaf(model, path, (jnp.asarray(f, leaf.dtype) * leaf[None]).astype(leaf.dtype))
        axes = set_leaf(axes, path, 0)
    return model, axes


def guard(stability_after: dict, held: dict, before: str, after: str) -> tuple[bool, str]:
    """(accept, why): accept the tuned gains only if their stability certificate holds
    (``stability_after['stable']``) and, on the held-out posterior draws ``held`` (label →
    ``tuning.montecarlo.summarise``), they diverge on no more draws than the start gains, hunt
    (a limit cycle, 'verdicts') on no more, have the lower median 3-D RMS error and a worst draw
    no worse than the start gains' worst: a gain set better in the median that loses one plant's
    loop is refused."""
    if not stability_after or not stability_after.get("stable"):
        return False, "the tuned gains' stability certificate does not hold"
    if before not in held or after not in held:
        return False, "no held-out posterior draws to compare on ([tuning.heldout] plants = 0)"
    b, a = held[before], held[after]
    if a["diverged_fraction"] > b["diverged_fraction"]:
        return False, (f"the tuned gains diverge on {a['diverged_fraction']:.0%} of the posterior draws, the start "
                       f"gains on {b['diverged_fraction']:.0%}")
    cb, ca = (s.get("verdicts", {}).get("limit cycle", 0) for s in (b, a))
    if ca > cb:
        return False, f"the tuned gains hunt (a limit cycle) on {ca} of the posterior draws, the start gains on {cb}"
    mb, ma = b["rms"]["3d"]["median"], a["rms"]["3d"]["median"]
    if mb is not None and (ma is None or not ma < mb):
        shown = "undefined (every draw diverged)" if ma is None else f"{ma:.4g} mm"
        return False, (f"the tuned gains' median 3-D RMS error on the posterior draws is {shown}, not below the start "
                       f"gains' {mb:.4g} mm")
    wb, wa = b["rms"]["3d"].get("worst"), a["rms"]["3d"].get("worst")
    if wb is not None and wa is not None and wa > wb:
        return False, (f"the tuned gains' worst posterior draw has a 3-D RMS error of {wa:.4g} mm, the start gains' "
                       f"worst {wb:.4g} mm")
    worst = "" if wa is None or wb is None else f", the worst draw {wa:.4g} mm against {wb:.4g} mm"
    return True, (f"certified stable; median 3-D RMS on {a['plants']} posterior draws {ma:.4g} mm against the start "
                  f"gains' {mb:.4g} mm{worst}")
