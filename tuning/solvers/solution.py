"""What every solver shares: why a run stopped (``Stopped``), what it returns (``Solution``), the
one ``evaluate`` of a trial point, the per-iteration history, the stopping test and the
progress line."""

from __future__ import annotations

import enum
import time
from typing import Callable, NamedTuple

import numpy as np


class Stopped(enum.StrEnum):
    """Why a run stopped. A ``str``: it compares, formats and is written to JSON as the value."""

    FTOL = "ftol"  # the loss fell by less than ftol (relative) over the last ``patience`` iterations (LM: three small drops in a row)
    GTOL = "gtol"  # the gradient's ∞-norm in θ is at most gtol (Levenberg-Marquardt: the decrease its Gauss-Newton step predicts is below the fit's threshold)
    NO_DESCENT = "no descent"  # no trial step decreased the loss (converged to the loss's resolution)
    ITERATIONS = "iterations"  # the cap on iterations (not converged)
    INTERRUPTED = "interrupted"  # Ctrl-C (or ``stop_after``): the state of the last finished iteration
    BUDGET = "time budget"  # the budget is spent: seconds of iterations, or rollouts of a search
    TARGET = "target"  # a search reached its target loss


class Solution(NamedTuple):
    """The result of ``tuning.solvers.minimise``, of every method."""

    theta: object  # final θ (a pytree, e.g. ``Gains`` of (n,) each): the last accepted point (a search: its best)
    best_theta: object  # θ of the lowest loss seen (= theta for L-BFGS, which only accepts decreases)
    best_loss: float
    history: dict  # gradient methods: per accepted iteration (0 = start), the keys of ``HISTORY``; searches: per generation, rollouts (cumulative), best, seconds (cumulative)
    iterations: int  # accepted iterations (the start point is iteration 0); searches: generations
    evaluations: int  # value+grad evaluations, rejected trials included; searches: rollouts
    stopped: Stopped
    compile_s: float  # [s] first call (trace + compile + run) of value+grad (nan for a search)
    traces: int  # times value+grad was traced (1; 0 for a search)


class Trial(NamedTuple):
    """One evaluation of a trial point x (3n,)."""

    f: float  # loss
    g: np.ndarray  # (3n,) gradient in θ, non-finite entries zeroed
    aux: dict  # the loss's aux (rms_mm, max_mm (3,) [mm], diverged, ...)
    ok: bool  # finite loss and a rollout that did not diverge: the point may be accepted
    seconds: float  # [s] wall time of the evaluation


class Step(NamedTuple):
    """What a solver's ``update`` did besides its new state."""

    accepted: bool  # a trial point was accepted (False: none decreased the loss, or all were rejected)
    aux: dict | None  # the accepted point's aux
    trials: int  # evaluations made
    rejected: int  # trials rejected as non-finite or diverged


def make_evaluate(vg: Callable, traces: Callable, unflatten: Callable, *, stepped: bool = False, flatten=None):
    """(evaluate, timing): ``evaluate(x, step) -> Trial`` of the flat point x (3n,) with the compiled
    ``vg(θ[, step]) -> ((loss, aux), grad)`` (``tuning.grad.value_and_grad``), θ = unflatten(x), the
    gradient flattened by ``flatten`` (default ``tuning.params.flatten``, of gains);
    ``step`` (int) is passed as an int32 when ``stepped``. timing: {'compile_s': [s] of the first
    call, 'evals': calls so far}. Raises ``RuntimeError`` once ``traces()`` exceeds 1."""
    from tuning import params

    flatten = params.flatten if flatten is None else flatten
    timing = {"compile_s": float("nan"), "evals": 0}

    def evaluate(x, step) -> Trial:
        t0 = time.perf_counter()
        (loss, aux), g = vg(unflatten(x), np.int32(step)) if stepped else vg(unflatten(x))
        loss = float(loss)
        dt = time.perf_counter() - t0
        if np.isnan(timing["compile_s"]):
            timing["compile_s"] = dt
        timing["evals"] += 1
        if traces() > 1:
            raise RuntimeError(f"value+grad was traced {traces()} times: something retraces per evaluation")
        ok = np.isfinite(loss) and not bool(aux["diverged"])
        return Trial(loss, np.asarray(flatten(g), dtype=float), aux, ok, dt)

    return evaluate, timing


HISTORY = ("loss", "rms_mm", "max_mm", "diverged", "grad_norm", "step", "trials", "rejected", "seconds", "theta")


def new_history(record=()) -> dict:
    """An empty history: the keys of ``HISTORY`` and the ``record``-ed aux names, each a list."""
    return {k: [] for k in HISTORY + tuple(record)}


def add_record(history, aux, *, f, g, step, trials, rejected, dt, x, record=()):
    """Append one accepted iteration: loss f, aux (rms_mm, max_mm (3,) [mm], diverged; a loss
    without tracking errors: NaN there), gradient g (3n,), step ‖Δx‖∞, trials and rejected trials,
    dt [s], x (3n,), the ``record``-ed aux scalars."""
    history["loss"].append(float(f))
    history["rms_mm"].append(np.asarray(aux.get("rms_mm", [np.nan] * 3)).tolist())
    history["max_mm"].append(np.asarray(aux.get("max_mm", [np.nan] * 3)).tolist())
    history["diverged"].append(bool(aux["diverged"]))
    history["grad_norm"].append(float(np.max(np.abs(g))))
    history["step"].append(float(step))
    history["trials"].append(int(trials))
    history["rejected"].append(int(rejected))
    history["seconds"].append(float(dt))
    history["theta"].append(np.asarray(x).tolist())
    for name in record:
        history.setdefault(name, []).append(np.asarray(aux[name]).item())


def converged(history, g, *, gtol: float, ftol: float, patience: int) -> Stopped | None:
    """The stopping test after an iteration: GTOL (‖g‖∞ ≤ gtol), FTOL (the loss fell by at most
    ftol·|loss| over the last ``patience`` iterations) or None."""
    if float(np.max(np.abs(g))) <= gtol:
        return Stopped.GTOL
    losses = history["loss"]
    if len(losses) > patience:
        old, new = losses[-1 - patience], losses[-1]
        if old - new <= ftol * abs(new):
            return Stopped.FTOL
    return None


def progress_line(it, total, *, loss, rms, mx, dt, width=20, extra=""):
    """``[####....] it/total loss …  rms x/y/z … mm  max … mm  dt s`` (rms, mx: (3,) [mm], or None
    for a loss without tracking errors: left out; dt [s])."""
    done = int(width * it / max(total, 1))
    bar = "#" * done + "." * (width - done)
    if rms is None or mx is None:
        return f"[{bar}] {it:4d}/{total} loss {loss:.6g}  {dt:.2f} s{extra}"
    r = "/".join(f"{x:.4f}" for x in rms)
    m = "/".join(f"{x:.4f}" for x in mx)
    return f"[{bar}] {it:4d}/{total} loss {loss:.6g}  rms x/y/z {r} mm  max {m} mm  {dt:.2f} s{extra}"


__all__ = ["Stopped", "Solution", "Trial", "Step", "make_evaluate", "HISTORY", "new_history", "add_record",
           "converged", "progress_line"]
