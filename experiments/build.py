"""From a merged config to the objects of a run: model, gains, reference, rollout config."""

from __future__ import annotations

import time
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

import hydrojax
from hydrojax.arm import DEFAULT_PARAMS, DEFAULT_URDF, build_model, default_task, load_params  # noqa: F401
from hydrojax.controllers import Gains, check_gains
from hydrojax.rollout import RolloutConfig
from hydrojax.path import PathTask, make_path_reference, read_path_csv, segments_path
from hydrojax.task import CircleTask, Reference, make_reference
from hydrojax.types import Model, PlantOptions
from experiments.config import ConfigError

# Default gains of the built-in arm, found by the Chang & Jung procedure:
# ``python -m experiments.default_gains`` (its docstring says how).
DEFAULT_GAINS = {
    "m_bar": [0.0032, 0.0128, 0.0032, 0.0032, 0.0008, 0.0016],  # [mA/(rad/s²)], J2 [mA/(m/s²)]
    "zeta": [1.0] * 6,
    "omega_n": [20.0] * 6,  # [rad/s]
}


class Run(NamedTuple):
    model: Model
    gains: Gains
    task: CircleTask | PathTask
    ref: Reference
    rcfg: RolloutConfig
    cfg: dict
    setup_s: float


def make_model(cfg: dict) -> Model:
    arm = cfg["arm"]
    urdf = arm["urdf"] or DEFAULT_URDF
    params = load_params(arm["params"] or DEFAULT_PARAMS)
    pay = params.get("payload", {})
    try:
        body = hydrojax.load_urdf(urdf, tool_link="tool" if not arm["urdf"] else None,
                                  payload_mass=arm["payload"], payload_p=pay.get("p", (0.0, 0.0, 0.0)))
        return build_model(body, params)
    except ValueError as err:
        raise ConfigError(f"arm: {err}") from None


def make_gains(cfg: dict, n: int) -> Gains:
    c = cfg["controller"]
    vals = {}
    for key in ("m_bar", "zeta", "omega_n"):
        v = np.atleast_1d(np.asarray(c[key] if np.size(c[key]) else DEFAULT_GAINS[key], dtype=float))
        if v.size == 1:
            v = np.full(n, v[0])
        if v.shape != (n,):
            raise ConfigError(f"controller.{key}: expected 1 or {n} values, got {v.size}")
        vals[key] = jnp.asarray(v)
    gains = Gains(**vals)
    check_gains(gains, c["L"])
    return gains


def make_task(cfg: dict, n: int):
    t = cfg["task"]
    arm_task = default_task() if not cfg["arm"]["urdf"] else {}
    centre = t["centre"] or arm_task.get("centre")
    q_nom = t["q_nominal"] or arm_task.get("q_nominal")
    if centre is None or q_nom is None:
        raise ConfigError("task.centre and task.q_nominal: required for an arm other than the built-in one")
    if len(q_nom) != n:
        raise ConfigError(f"task.q_nominal: expected {n} values, got {len(q_nom)}")
    try:
        if t["path"]:
            task = read_path_csv(t["path"], ramp=t["ramp"])
        elif t["segments"]:
            task = segments_path(t["start"], t["segments"], ramp=t["ramp"])
        else:
            task = CircleTask(centre=tuple(centre), radius=t["radius"], speed=t["speed"], revolutions=t["revolutions"],
                              ramp=t["ramp"], plane=tuple(tuple(a) for a in t["plane"]))
    except ValueError as err:
        raise ConfigError(f"task: {err}" if not t["path"] else str(err)) from None
    return task, jnp.asarray(q_nom, dtype=float)


def make_ref(model, task, L: float, q_nom) -> Reference:
    """The ``Reference`` of a circle or a tool path (IK solved and checked)."""
    if isinstance(task, PathTask):
        return make_path_reference(model, task, L, q_nom)
    return make_reference(model, task, L, q_nom)


def truncate(ref: Reference, horizon: float, L: float) -> Reference:
    """The first ``horizon`` seconds of a reference (all of it if shorter), at least 1 period."""
    K = ref.q_d.shape[0] - 1
    k = min(K, max(1, int(round(horizon / L))))
    R_d = ref.R_d if ref.R_d.ndim == 2 else ref.R_d[: k + 1]
    return Reference(t=ref.t[: k + 1], p_d=ref.p_d[: k + 1], R_d=R_d, q_d=ref.q_d[: k + 1])


def make_rollout_config(cfg: dict) -> RolloutConfig:
    p = cfg["plant"]
    return RolloutConfig(controller=cfg["controller"]["kind"], L=cfg["controller"]["L"],
                         plant=PlantOptions(**p))


def build(cfg: dict) -> Run:
    """Everything a run needs; the IK of the reference is solved here (once)."""
    t0 = time.perf_counter()
    model = make_model(cfg)
    gains = make_gains(cfg, model.n)
    task, q_nom = make_task(cfg, model.n)
    rcfg = make_rollout_config(cfg)
    try:
        ref = make_ref(model, task, rcfg.L, q_nom)
    except ValueError as err:
        raise ConfigError(f"task: {err}") from None
    return Run(model, gains, task, ref, rcfg, cfg, time.perf_counter() - t0)
