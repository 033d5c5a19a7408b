"""Checkpoints of ``tuning.solvers.minimise``: one .npz, written atomically (temporary file,
fsync, ``os.replace``), holding θ (x), the gradient there (g), the solver's memory (L-BFGS pairs
S0.., Y0..; Adam's optax leaves opt0..) as arrays and, as JSON (member ``state.json``), the loss,
the iteration, the history, the method, the caller's ``meta``, 'pairs' and 'lr_scale'."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from: unreadable, truncated, or written by another run."""


def _save(path, arrays: dict, state: dict):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(arrays)
    arrays["state.json"] = np.frombuffer(json.dumps(state).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load(path):
    with np.load(path) as z:
        arrays = {k: np.asarray(z[k]) for k in z.files if k != "state.json"}
        state = json.loads(bytes(z["state.json"]).decode())
    return arrays, state


def save(path, solver_state, *, solver, iteration: int, history: dict, method: str, meta: dict | None = None):
    """Write the state of a run atomically to the .npz ``path``: ``solver_state`` (x, f, g and the
    memory, packed by ``solver.state_arrays``), the iteration and the history."""
    arrays, info = solver.state_arrays(solver_state)
    arrays = {"x": np.asarray(solver_state.x), "g": np.asarray(solver_state.g), **arrays}
    _save(path, arrays, {"loss": solver_state.f, "iteration": iteration, "history": history, "pairs": info["pairs"],
                         "meta": meta or {}, "method": method, "lr_scale": info["lr_scale"]})


def load(path, *, solver, n_theta: int, method: str, meta: dict | None = None, cfg=None, unflatten=None):
    """(solver_state, iteration, history) saved at ``path`` (``solver.from_arrays`` unpacks the
    memory). ``CheckpointError`` when the file is unreadable or truncated, was written with
    another ``meta`` or method, or holds θ of another size than ``n_theta``."""
    try:
        arrays, st = _load(path)
        st["loss"], st["iteration"], st["history"], st["pairs"], st["lr_scale"]  # noqa: B018 (all present)
    except Exception as err:  # noqa: BLE001 - truncated zip, missing arrays, bad JSON
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: "
                              f"{' '.join(str(err).split())[:200]})") from None
    if meta is not None and st.get("meta") != meta:
        raise CheckpointError(f"{path}: written by a different run (config or start gains differ); "
                              "delete it or run without --resume")
    if st.get("method") != method:
        raise CheckpointError(f"{path}: written by the {st.get('method')!r} method, not {method!r}")
    if np.asarray(arrays.get("x")).shape != (n_theta,):
        raise CheckpointError(f"{path}: its gains have {np.asarray(arrays.get('x')).size} numbers, "
                              f"this run's {n_theta}")
    state = solver.from_arrays(arrays, st, cfg=cfg, unflatten=unflatten)
    return state, st["iteration"], st["history"]


__all__ = ["CheckpointError", "save", "load"]
