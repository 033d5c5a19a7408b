"""Gradient-based gain tuning: an optax loop over the unconstrained gain parameters θ.

    θ ← θ + optax(clip_by_global_norm → Adam)(∇θ loss),   skipped where the gradient is not finite
    (``optax.apply_if_finite``).

Stopping rules: ``iterations`` cap; patience: stop when the best loss has not improved by more
than ``rtol`` (relative) for ``patience`` consecutive iterations. Value and gradient come from one
jit-compiled function (reverse mode by default, ``mode="fwd"`` for forward mode over the 3n
parameters), traced once: a second trace raises (no silent retracing). Checkpoints hold θ, the
optimiser state, the iteration, the history and the best point; they are written atomically
(temporary file, then ``os.replace``) every ``checkpoint_every`` iterations, and ``resume=True``
continues from one, giving bit-for-bit the result of an uninterrupted run (same compiled function,
same inputs, same order of operations).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hydrojax.controllers import Gains
from tuning import interrupt, params


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from: unreadable, truncated, or written by another run."""


@dataclasses.dataclass(frozen=True)
class OptConfig:
    """iterations: cap; lr: Adam step in θ units (θ = 0 is the box centre in log space);
    clip: global-norm gradient clip; rtol, patience: stopping rule (see module doc);
    checkpoint_every: iterations between checkpoints; mode: 'rev' | 'fwd' gradient;
    optimiser: 'adam' | 'sgd'; max_bad_steps: consecutive non-finite gradients before
    ``apply_if_finite`` lets one through (it then raises here instead)."""

    iterations: int = 40
    lr: float = 0.1
    clip: float = 1.0
    rtol: float = 1e-4
    patience: int = 8
    checkpoint_every: int = 5
    mode: str = "rev"
    optimiser: str = "adam"
    max_bad_steps: int = 5

    def __post_init__(self):
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not self.clip > 0:
            raise ValueError(f"clip must be > 0, got {self.clip}")
        if not self.rtol >= 0:
            raise ValueError(f"rtol must be >= 0, got {self.rtol}")
        if self.patience < 1:
            raise ValueError(f"patience must be >= 1, got {self.patience}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.mode not in ("rev", "fwd"):
            raise ValueError(f"mode must be 'rev' or 'fwd', got {self.mode!r}")
        if self.optimiser not in ("adam", "sgd"):
            raise ValueError(f"optimiser must be 'adam' or 'sgd', got {self.optimiser!r}")


class Result(NamedTuple):
    theta: Gains  # final θ (n,) each
    best_theta: Gains  # θ of the lowest loss seen
    best_loss: float
    history: dict  # lists per iteration: loss, rms_mm (3,), max_mm (3,), diverged, grad_norm, seconds
    iterations: int  # iterations done (evaluations of value+grad)
    stopped: str  # 'iterations' | 'patience'
    compile_s: float  # [s] first call (trace + compile + run) of value+grad
    traces: int  # times value+grad was traced (1)


def make_optimiser(cfg: OptConfig) -> optax.GradientTransformation:
    base = optax.adam(cfg.lr) if cfg.optimiser == "adam" else optax.sgd(cfg.lr)
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(cfg.clip), base), cfg.max_bad_steps)


def value_and_grad(loss_fn: Callable, mode: str = "rev"):
    """jit-compiled θ → ((loss, aux), grad) of ``loss_fn(θ) -> (loss, aux)``; non-finite gradient
    entries are zeroed (the divergence guard's last line). Returns (fn, traces) where
    ``traces()`` counts how often it was traced."""
    count = [0]

    def f(theta):
        count[0] += 1
        if mode == "rev":
            (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(theta)
        else:
            g, (loss, aux) = jax.jacfwd(lambda t: (lambda la: (la[0], la))(loss_fn(t)), has_aux=True)(theta)
        g = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
        return (loss, aux), g

    return jax.jit(f), lambda: count[0]


# --- checkpoints -----------------------------------------------------------------------------

def save_checkpoint(path, theta, opt_state, iteration, history, best_theta, best_loss, stale, meta=None):
    """Atomic write of the loop state to ``path`` (.npz): write ``path.tmp``, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for name, x in zip(Gains._fields, theta):
        arrays[f"theta.{name}"] = np.asarray(x)
    for name, x in zip(Gains._fields, best_theta):
        arrays[f"best.{name}"] = np.asarray(x)
    for i, leaf in enumerate(jax.tree.leaves(opt_state)):
        arrays[f"opt.{i}"] = np.asarray(leaf)
    state = {"iteration": int(iteration), "history": history, "best_loss": float(best_loss), "stale": int(stale),
             "meta": meta or {}}
    arrays["state.json"] = np.frombuffer(json.dumps(state).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path, opt_state_like):
    """(theta, opt_state, iteration, history, best_theta, best_loss, stale, meta) from ``path``;
    ``opt_state_like``: an optimiser state of the same structure (e.g. ``tx.init(theta0)``)."""
    with np.load(path) as z:
        theta = Gains(*(jnp.asarray(z[f"theta.{k}"]) for k in Gains._fields))
        best = Gains(*(jnp.asarray(z[f"best.{k}"]) for k in Gains._fields))
        leaves, treedef = jax.tree.flatten(opt_state_like)
        if sum(k.startswith("opt.") for k in z.files) != len(leaves):
            raise ValueError(f"checkpoint {path}: optimiser state does not match this optimiser")
        new = [jnp.asarray(z[f"opt.{i}"], dtype=jnp.asarray(l).dtype) for i, l in enumerate(leaves)]
        state = json.loads(bytes(z["state.json"]).decode())
    opt_state = jax.tree.unflatten(treedef, new)
    return theta, opt_state, state["iteration"], state["history"], best, state["best_loss"], state["stale"], state["meta"]


# --- progress --------------------------------------------------------------------------------

def progress_line(it, total, loss, rms, mx, dt, width=20):
    done = int(width * it / max(total, 1))
    bar = "#" * done + "." * (width - done)
    r = "/".join(f"{x:.4f}" for x in rms)
    m = "/".join(f"{x:.4f}" for x in mx)
    return f"[{bar}] {it:4d}/{total} loss {loss:.6g}  rms x/y/z {r} mm  max {m} mm  {dt:.2f} s/it"


# --- the loop --------------------------------------------------------------------------------

def optimise(loss_fn: Callable, theta0: Gains, cfg: OptConfig = OptConfig(), checkpoint=None, resume=False,
             log=None, meta=None, stop_after=None, compiled=None) -> Result:
    """Minimise ``loss_fn(θ) -> (loss, aux)`` (aux with rms_mm, max_mm, diverged) from θ0.

    checkpoint: path of the .npz checkpoint (None: none written); resume: continue from it if it
    exists; log: callable taking a progress line (default: print to stderr; False: silent);
    meta: JSON-able dict stored in the checkpoint (and compared on resume: a mismatch raises);
    stop_after: stop (as if interrupted) after this many iterations in total — for tests.
    Ctrl-C under ``tuning.interrupt.watching()`` stops the same way (stopped = 'interrupted',
    checkpoint of the last finished iteration); a checkpoint that cannot be resumed from raises
    ``CheckpointError``.
    compiled: an existing ``value_and_grad(loss_fn, cfg.mode)`` pair to reuse (its compilation is
    then shared between runs; the trace guard still holds across them).
    """
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if log is None else (log or (lambda s: None))
    tx = make_optimiser(cfg)
    vg, traces = compiled if compiled is not None else value_and_grad(loss_fn, cfg.mode)

    theta = jax.tree.map(jnp.asarray, theta0)
    opt_state = tx.init(theta)
    it, stale = 0, 0
    history = {"loss": [], "rms_mm": [], "max_mm": [], "diverged": [], "grad_norm": [], "seconds": []}
    best_theta, best_loss = theta, float("inf")
    if resume and checkpoint is not None and Path(checkpoint).exists():
        # --- reliability: a checkpoint that is not this run's is a CheckpointError, never a crash ---
        try:
            theta, opt_state, it, history, best_theta, best_loss, stale, old_meta = load_checkpoint(checkpoint, opt_state)
        except Exception as err:  # noqa: BLE001 - truncated zip, missing arrays, bad JSON, wrong dtype
            raise CheckpointError(f"{checkpoint}: not a readable checkpoint ({type(err).__name__}: "
                                  f"{' '.join(str(err).split())[:200]})") from None
        if meta is not None and old_meta != meta:
            raise CheckpointError(f"{checkpoint}: written by a different run (its {old_meta}, this run's {meta})")
        if jax.tree.map(jnp.shape, theta) != jax.tree.map(jnp.shape, theta0):
            raise CheckpointError(f"{checkpoint}: its gains have shapes {jax.tree.map(jnp.shape, theta)}, "
                                  f"this run's {jax.tree.map(jnp.shape, theta0)}")
        # --- end reliability ---
        log(f"resumed from {checkpoint} at iteration {it} (best loss {best_loss:.6g})")
    compile_s = float("nan")
    stopped = "iterations"
    if stale >= cfg.patience:
        stopped = "patience"
    while it < cfg.iterations and stopped != "patience":
        if stop_after is not None and it >= stop_after or interrupt.requested():  # (reliability)
            stopped = "interrupted"
            break
        t0 = time.perf_counter()
        try:  # (reliability) Ctrl-C drops the iteration in flight; the state is the last finished one
            with interrupt.abortable():
                (loss, aux), g = vg(theta)
                loss = float(loss)
        except KeyboardInterrupt:
            stopped = "interrupted"
            if not interrupt.active():  # library use: save, then Python's usual KeyboardInterrupt
                if checkpoint is not None:
                    save_checkpoint(checkpoint, theta, opt_state, it, history, best_theta, best_loss, stale, meta)
                raise
            break
        dt = time.perf_counter() - t0
        if np.isnan(compile_s):
            compile_s = dt  # first call of this run: trace + compile (if not compiled before) + run
        if traces() > 1:
            raise RuntimeError(f"value+grad was traced {traces()} times: something retraces per iteration")
        gnorm = float(optax.tree.norm(g))
        rms, mx = np.asarray(aux["rms_mm"]).tolist(), np.asarray(aux["max_mm"]).tolist()
        history["loss"].append(loss)
        history["rms_mm"].append(rms)
        history["max_mm"].append(mx)
        history["diverged"].append(bool(aux["diverged"]))
        history["grad_norm"].append(gnorm)
        history["seconds"].append(dt)
        improved = np.isfinite(loss) and (not np.isfinite(best_loss) or loss < best_loss - cfg.rtol * abs(best_loss))
        stale = 0 if improved else stale + 1
        if np.isfinite(loss) and loss < best_loss:
            best_loss, best_theta = loss, theta
        it += 1
        log(progress_line(it, cfg.iterations, loss, rms, mx, dt))
        if stale >= cfg.patience:
            stopped = "patience"
        else:
            updates, opt_state = tx.update(g, opt_state, theta)
            theta = optax.apply_updates(theta, updates)
        if checkpoint is not None and (it % cfg.checkpoint_every == 0 or it == cfg.iterations or stopped == "patience"):
            save_checkpoint(checkpoint, theta, opt_state, it, history, best_theta, best_loss, stale, meta)
    if checkpoint is not None and stopped == "interrupted":
        save_checkpoint(checkpoint, theta, opt_state, it, history, best_theta, best_loss, stale, meta)
        log(f"interrupted after iteration {it}; checkpoint written to {checkpoint}")
    return Result(theta=theta, best_theta=best_theta, best_loss=best_loss, history=history, iterations=it,
                  stopped=stopped, compile_s=compile_s, traces=traces())


__all__ = ["OptConfig", "Result", "CheckpointError", "optimise", "value_and_grad", "make_optimiser", "save_checkpoint",
           "load_checkpoint", "progress_line"]
