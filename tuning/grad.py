"""Value and gradient of a tuning loss, in reverse or forward mode (or the cheaper one, chosen by size).

Two ways to differentiate a closed-loop rollout with respect to P parameters:
  reverse  nested checkpointing (``RolloutConfig.segment``): the periods run forward about three
           times plus one backward sweep, whatever P is (≈ 5.5× the forward loss on the circle);
  forward  P tangents carried through the scan next to the state (``jax.jacfwd``: one batched
           JVP, the tangents side by side in the carry, the sensitivity propagation of
           DiffTune-style tuners): no stored residuals and no recomputation, but a cost growing
           with P (≈ 1 + 0.55 P forward losses; 11× for the 18 gains of the 6-joint arm).
``auto`` takes forward mode up to ``FWD_MAX_PARAMS`` parameters, where 1 + 0.55 P stays below the
reverse cost, and reverse mode above it (measured by ``python -m experiments.studies.bench_grad``).

``value_and_grad(loss_fn, mode)`` is the one value+gradient of the tuner (``tuning.solvers``
re-exports it; ``tuning.solvers.minimise`` compiles it in ``OptConfig.mode``, 'rev' by default,
which is also this function's default: 'auto' is asked for by name):
``loss_fn(θ, *args) -> (loss, aux)`` (args not differentiated, e.g. the iteration of a loss that
resamples its plants); returns (jit-compiled (θ, *args) → ((loss, aux), grad), traces) with the
non-finite gradient entries zeroed (a dict aux gets their count as 'grad_nonfinite'),
``traces()`` counting the traces.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("rev", "fwd", "auto")
FWD_MAX_PARAMS = 8  # forward mode while 1 + 0.55 P < 5.5 (the reverse/forward-loss ratio measured)


def n_params(theta) -> int:
    """Number of scalar parameters of a pytree θ."""
    return int(sum(np.prod(np.shape(x), dtype=int) for x in jax.tree.leaves(theta)))


def choose_mode(theta, mode: str = "auto") -> str:
    """'rev' or 'fwd' for parameters θ: ``mode`` itself unless it is 'auto'."""
    if mode not in MODES:
        raise ValueError(f"gradient mode must be one of {MODES}, got {mode!r}")
    if mode != "auto":
        return mode
    return "fwd" if n_params(theta) <= FWD_MAX_PARAMS else "rev"


def value_and_grad(loss_fn: Callable, mode: str = "rev"):
    """jit-compiled (θ, *args) → ((loss, aux), grad) of ``loss_fn(θ, *args) -> (loss, aux)``, the
    gradient in θ alone, in ``mode``
    ('rev' | 'fwd' | 'auto', see the module docstring); non-finite gradient entries are zeroed
    and, where aux is a dict, counted in ``aux['grad_nonfinite']``.
    Returns (fn, traces) where ``traces()`` counts how often fn was traced."""
    if mode not in MODES:  # the name is checked now, not at trace time
        raise ValueError(f"gradient mode must be one of {MODES}, got {mode!r}")
    count = [0]

    def f(theta, *args):
        count[0] += 1
        if choose_mode(theta, mode) == "rev":
            (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(theta, *args)
        else:
            g, (loss, aux) = jax.jacfwd(lambda t: (lambda la: (la[0], la))(loss_fn(t, *args)), has_aux=True)(theta)
        if isinstance(aux, dict):  # how many entries the zeroing below hides (0 on a healthy loss)
            aux = {**aux, "grad_nonfinite": sum(jnp.sum(~jnp.isfinite(x)) for x in jax.tree.leaves(g))}
        g = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
        return (loss, aux), g

    return jax.jit(f), lambda: count[0]


def _signature(theta) -> tuple:
    """What a jit-compiled program of θ is keyed by: θ's tree structure, shapes and dtypes."""
    leaves, tree = jax.tree.flatten(theta)
    return tree, tuple((np.shape(x), jnp.result_type(x)) for x in leaves)


def value_and_grad_parts(parts: dict, combine: Callable, mode: str = "rev"):
    """``value_and_grad`` of ``combine({name: part(θ)})`` for a loss that is a sum of parts
    (``parts``: name → θ → (value, aux); ``combine``: their outputs → (loss, aux), the loss being
    the sum of the values), with each part compiled as its own program: the parts compile one
    after another, then run side by side in threads.

    Why: the robust objective's parts (the nominal circle, the sampled plants, the margins) share
    nothing but θ. Compiling them at once (one thread each) held every compilation's memory at the
    same moment, the tune's peak resident memory; one after the other the peak is that of the
    largest (at the cost of the sum of the compile times on a machine with cores to spare). Once
    compiled (the first call with θ of a given structure, shapes and dtypes), the programs run on
    separate cores (JAX releases the GIL while a program runs). The gradient is the sum of the
    parts' gradients, so the values are those of the single program up to the order of
    floating-point sums; a non-finite gradient entry is zeroed per part, so one term's NaN does
    not wipe the others' gradient there.

    Returns (fn, traces) with the contract of ``value_and_grad``; ``traces()`` is the largest
    trace count of any part."""
    from concurrent.futures import ThreadPoolExecutor

    fns = {name: value_and_grad(f, mode) for name, f in parts.items()}
    compiled = set()  # the θ signatures every part has been compiled for

    def run(theta):
        key = _signature(theta)
        if key not in compiled:  # compile (and run) each part in turn: one compilation at a time
            outs = {name: jax.block_until_ready(f[0](theta)) for name, f in fns.items()}
            compiled.add(key)
        else:  # a pool per call (a few threads against seconds of work): nothing outlives the call
            with ThreadPoolExecutor(max_workers=len(fns), thread_name_prefix="loss-part") as pool:
                futures = {name: pool.submit(lambda f=f: jax.block_until_ready(f[0](theta))) for name, f in fns.items()}
                outs = {name: fut.result() for name, fut in futures.items()}
        loss, aux = combine({name: o[0] for name, o in outs.items()})
        g = jax.tree.map(lambda *gs: sum(gs), *(o[1] for o in outs.values()))
        if isinstance(aux, dict):
            aux = {**aux, "grad_nonfinite": sum(o[0][1]["grad_nonfinite"] for o in outs.values()
                                                if isinstance(o[0][1], dict))}
        return (loss, aux), g

    return run, lambda: max(t() for _, t in fns.values())


__all__ = ["MODES", "FWD_MAX_PARAMS", "n_params", "choose_mode", "value_and_grad", "value_and_grad_parts"]
