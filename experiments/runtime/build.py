"""From a merged config to the objects of a run: model, gains, reference, rollout config, and the
library arguments of its [tuning] and [montecarlo] sections."""

from __future__ import annotations

import time
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

import hydrojax
from experiments.runtime import config
from experiments.runtime.config import ConfigError
from hydrojax.analysis.operating import with_model_basis
from hydrojax.arm import (
    DEFAULT_PARAMS,
    DEFAULT_URDF,
    build_model,
    default_task,
    gains_table,
    load_params,
    payload_of,
)
from hydrojax.controllers import FEEDBACK, Gains, GainsFF, check_gains, feedforward
from hydrojax.joint_path import JointTask, read_task, task_reference
from hydrojax.path import PathTask
from hydrojax.rollout import RolloutConfig
from hydrojax.task import CircleTask, Reference
from hydrojax.types import Model


class Run(NamedTuple):
    model: Model
    gains: Gains
    task: CircleTask | PathTask | JointTask
    ref: Reference
    rcfg: RolloutConfig
    cfg: dict
    setup_s: float


def make_model(cfg: dict) -> Model:
    """The ``Model`` of [arm]; ``ConfigError`` naming arm.urdf / arm.params, the file and the key."""
    return _arm(cfg)[1]


def _arm(cfg: dict):
    """(the actuator table of arm.params, the ``Model`` of [arm]): ``make_model``."""
    arm = cfg["arm"]
    urdf = arm["urdf"] or DEFAULT_URDF
    where = f"arm.params ({arm['params']})" if arm["params"] else "built-in actuator table"
    try:
        params = load_params(arm["params"] or DEFAULT_PARAMS)
        _, pay_p = payload_of(params)
    except (ValueError, OSError) as err:
        raise ConfigError(f"{where}: {_reason(err)}") from None
    try:
        body = hydrojax.load_urdf(urdf, tool_link="tool" if not arm["urdf"] else None,
                                  payload_mass=arm["payload"], payload_p=pay_p)
    except (ValueError, OSError) as err:
        raise ConfigError(f"arm.urdf: {_reason(err)}") from None
    try:
        return params, build_model(body, params)
    except ValueError as err:
        raise ConfigError(f"{where}: {_reason(err)}") from None


def _reason(err: BaseException) -> str:
    if isinstance(err, FileNotFoundError) and err.filename is not None:
        return f"file not found: {err.filename}"
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror}"
    return str(err)


def _feedforward_kind(cfg: dict) -> str:
    """[controller] feedforward, checked against its coefficients ``ff``."""
    c = cfg["controller"]
    kind = c.get("feedforward", "none")
    if np.size(c["ff"]) and kind == "none":
        raise ConfigError("controller.ff: feed-forward coefficients given, but controller.feedforward is 'none' "
                          "(set it to 'velocity' or 'model', or remove ff)")
    return kind


def _gain_values(cfg: dict, dflt: dict, n: int, kind: str) -> dict:
    """The (n,) arrays of the gains of [controller] (``dflt`` where a key is empty; a single value
    for every joint), ``ff`` among them unless the feed-forward ``kind`` is 'none'; ``ConfigError``
    naming the key."""
    c = cfg["controller"]
    keys = FEEDBACK + (("ff",) if kind != "none" else ())
    vals = {}
    for key in keys:
        if not np.size(c[key]) and key not in dflt:
            raise ConfigError(f"controller.{key}: required (the arm's parameter table has no [gains] {key})")
        v = np.atleast_1d(np.asarray(c[key] if np.size(c[key]) else dflt[key], dtype=float))
        if v.size == 1:
            v = np.full(n, v[0])
        if v.shape != (n,):
            raise ConfigError(f"controller.{key}: expected 1 or {n} values, got {v.size}")
        vals[key] = jnp.asarray(v)
    return vals


def _task_values(cfg: dict):
    """(circle, q_nominal) of [task], its keys checked: the circle (None when a file or segments
    give the task) and the nominal joints (the built-in arm's where not given)."""
    t = cfg["task"]
    arm_task = default_task() if not cfg["arm"]["urdf"] else {}
    centre = t["centre"] or arm_task.get("centre")
    q_nom = t["q_nominal"] or arm_task.get("q_nominal")
    if centre is None or q_nom is None:
        raise ConfigError("task.centre and task.q_nominal: required for an arm other than the built-in one")
    _unit_slips(t, centre, q_nom)
    if t["joints"] or t["path"] or t["segments"]:
        return None, q_nom
    try:
        return config.make(cfg, "task", centre=tuple(centre), plane=tuple(tuple(a) for a in t["plane"])), q_nom
    except ValueError as err:
        raise ConfigError(f"task: {err}") from None


def _check_q_nominal(q_nom, n: int) -> None:
    if len(q_nom) != n:
        raise ConfigError(f"task.q_nominal: expected {n} values, got {len(q_nom)}")


MAX_RADIUS = 5.0  # [m] a circle radius beyond this is no arm's task: a length in mm
MAX_COORD = 50.0  # [m] a point this far from the base is no arm's workspace: a length in mm


def _unit_slips(t: dict, centre, q_nom) -> None:
    """``ConfigError`` for the values of [task] that only a unit slip gives: a length in mm (the
    config takes m) or a joint position in degrees (it takes rad; m for a prismatic joint)."""
    import math

    if not (t["path"] or t["segments"]) and t["radius"] > MAX_RADIUS:
        raise ConfigError(f"task.radius: {t['radius']:g} m is larger than any arm's circle (> {MAX_RADIUS:g} m): "
                          f"it looks like mm; give it in m ({t['radius']:g} mm = {t['radius'] * 1e-3:g} m)")
    for key, pts in (("task.centre", centre), ("task.start", t["start"])):
        for i, x in enumerate(pts or []):
            if abs(x) > MAX_COORD:
                raise ConfigError(f"{key}[{i}]: {x:g} m is farther than any arm reaches "
                                  f"(> {MAX_COORD:g} m): it looks like mm; give it in m")
    for j, q in enumerate(q_nom):
        if abs(float(q)) > 2 * math.pi:
            raise ConfigError(f"task.q_nominal[{j}]: {float(q):g} is beyond one turn (2 pi rad): joint positions are in "
                              f"rad (m for a prismatic joint); it looks like degrees ({float(q):g} deg = "
                              f"{math.radians(float(q)):.6g} rad)")


class Parts(NamedTuple):
    """What a config makes, checked, short of the task's reference (``parts``)."""

    model: Model
    gains: Gains
    task: CircleTask | PathTask | JointTask
    q_nominal: jnp.ndarray  # (n,) the joints the inverse kinematics starts from
    rcfg: RolloutConfig


def parts(cfg: dict, model: Model | None = None) -> Parts:
    """Every check of ``build`` short of solving the inverse kinematics of the task, in two
    steps: the files first (``_from_files``: the arm built unless ``model`` is given, the task's
    file read), then the config's own values against them: the circle and q_nominal of [task],
    the gains of [controller], the task's memory and length and the rollout config against the
    arm (``check_run``), the gains against the control period. ``ConfigError`` naming the key or
    the file."""
    rcfg = make_rollout_config(cfg)
    kind = _feedforward_kind(cfg)
    model, dflt, task = _from_files(cfg, model, kind)
    circle, q_nom = _task_values(cfg)
    _check_q_nominal(q_nom, model.n)
    vals = _gain_values(cfg, dflt, model.n, kind)
    task = task or circle
    check_run(rcfg, model, task, cfg)
    gains = (GainsFF if "ff" in vals else Gains)(**vals)
    check_gains(gains, rcfg.L)
    return Parts(model, gains, task, jnp.asarray(q_nom, dtype=float), rcfg)


def _from_files(cfg: dict, model: Model | None, kind: str):
    """(model, gain defaults, the task of the files or None): the arm (``_arm``, unless
    given); what fills the empty keys of [controller]: the arm's [gains] table and, for ``ff``,
    the default feed-forward coefficients of ``kind`` for the arm's actuators; the task of
    task.joints / task.path / task.segments (``hydrojax.joint_path.read_task``; None: a circle)."""
    t, ff = cfg["task"], cfg["controller"]["ff"]
    if model is None:  # the actuator table read once, for the arm and its [gains]
        params, model = _arm(cfg)
    else:
        params = load_params(cfg["arm"]["params"] or DEFAULT_PARAMS)
    dflt = gains_table(params) or gains_table()
    if kind != "none" and not np.size(ff):
        dflt = {**dflt, "ff": feedforward.default_coefficient(kind, model.hyd)}
    try:
        task = read_task(model.n, joints=t["joints"], path=t["path"], segments=t["segments"], start=t["start"],
                         ramp=t["ramp"])
    except ValueError as err:
        raise ConfigError(str(err) if (t["path"] or t["joints"]) else f"task: {err}") from None
    return model, dflt, task


def check_run(rcfg: RolloutConfig, model: Model, task, cfg: dict) -> None:
    """The task's memory and length (``check_task_memory``), then the rollout config against the
    arm (``check_against_arm``); ``ConfigError`` naming the key."""
    check_task_memory(task.duration, rcfg.L, model.n, substeps=rcfg.plant.substeps)
    check_against_arm(rcfg, model, cfg)


DITHER_MAX = 0.25  # of the rated current: a valve driver's dither is a few per cent of it (servo and
# proportional valve drivers, hydrojax.types.PlantOptions.dither_mA; the built-in arm's: 3 %); a
# quarter of it is far outside the class


def check_against_arm(rcfg: RolloutConfig, model: Model, cfg: dict | None = None) -> None:
    """``ConfigError`` for values that are out of range for this arm's valves
    (``hydrojax.types.Hydraulics.u_max``, the rated current): a [plant] dither beyond
    ``DITHER_MAX`` of it, or a [montecarlo.params] factor on the dead band or hysteresis whose
    largest draw (a bounded distribution's ``high``) is beyond the actuator table's limits
    (``hydrojax.arm.VALVE_WIDTHS``)."""
    from hydrojax.arm import VALVE_WIDTHS

    u = np.asarray(model.hyd.u_max, float)
    u_max = float(np.min(u))
    d = rcfg.plant.dither_mA
    if d > DITHER_MAX * u_max:
        raise ConfigError(f"plant.dither_mA: {d:g} mA is {d / u_max:.3g} times the valves' rated current "
                          f"({u_max:g} mA, [actuators] u_max); a valve driver's dither is a few per cent of it: "
                          f"give at most {DITHER_MAX * u_max:g} mA")
    if cfg is None:
        return
    from tuning.plants import parse_spec

    dists = {d.name: d for d in parse_spec(cfg["montecarlo"]["params"]).dists}  # with the defaults
    for key, most, what in VALVE_WIDTHS:
        d = dists.get(key)
        if d is None or d.kind not in ("uniform", "truncnormal"):  # bounded draws only
            continue
        high = d.args[-1]
        nominal = np.asarray(getattr(model.nl, key), float)
        worst = float(np.max(high * nominal / (most * np.broadcast_to(u, nominal.shape))))
        if worst > 1:
            given = "" if key in cfg["montecarlo"]["params"] else " (the default)"
            raise ConfigError(f"montecarlo.params.{key}.high: a factor of {high:g}{given} on the arm's {key} draws up to "
                              f"{worst * most:.3g} times the valve's rated current; {what}: at most {most:.0%} of it "
                              f"(a factor of at most {high / worst:.3g} on this arm)")


def truncate(ref: Reference, horizon: float, L: float) -> Reference:
    """The first ``horizon`` seconds of a reference (all of it if shorter), at least 1 period."""
    K = ref.q_d.shape[0] - 1
    k = min(K, max(1, int(round(horizon / L))))
    R_d = ref.R_d if ref.R_d.ndim == 2 else ref.R_d[: k + 1]
    return Reference(t=ref.t[: k + 1], p_d=ref.p_d[: k + 1], R_d=R_d, q_d=ref.q_d[: k + 1],
                     ff=None if ref.ff is None else ref.ff[:k])


def make_rollout_config(cfg: dict) -> RolloutConfig:
    """The ``RolloutConfig`` of [controller] and [plant] (``ConfigError`` naming the key)."""
    return config.make(cfg, "controller", plant=config.make(cfg, "plant"))


def task_bytes(periods: int, n: int) -> int:
    """[bytes] rough size of the arrays of a task of ``periods`` control periods on an n-joint arm:
    the reference (t, p_d, R_d, q_d: 13 + n numbers per period), a trajectory (q, v, P_L, u and
    the tool error: 4n + 3) each on the device and on the host, and the per-link poses of the
    vmapped forward kinematics that checks the inverse kinematics (12 n), all float64."""
    return int(periods) * 8 * (2 * (13 + n + 4 * n + 3) + 12 * n)


def check_task_memory(duration: float, L: float, n: int, *, substeps: int = 1) -> None:
    """``ConfigError`` when the task's arrays would not fit in the available memory, or its rollout
    would take more than ``config.MAX_PLANT_STEPS`` plant steps (periods × substeps)."""
    from experiments.runtime import errors

    periods = duration / L
    try:
        errors.check_memory(task_bytes(int(min(periods, 1e18)), n),
                            f"task ({periods:,.0f} control periods of {L * 1e3:g} ms: {duration:g} s)",
                            "shorten it (task.revolutions, task.speed) or lengthen controller.L")
    except errors.UserError as err:
        raise ConfigError(str(err)) from None
    if periods * substeps > config.MAX_PLANT_STEPS:
        key = "plant.substeps" if substeps > 1 else "task"
        raise ConfigError(f"{key}: {periods:,.0f} control periods of {L * 1e3:g} ms ({duration:g} s) × {substeps} plant "
                          f"substeps is {periods * substeps:.3g} plant steps per rollout, more than "
                          f"{config.MAX_PLANT_STEPS:.0e} (an hour or more); shorten the task (task.revolutions, "
                          "task.speed) or lower plant.substeps")


def build(cfg: dict, *, model: Model | None = None) -> Run:
    """Everything a run needs; the IK of the reference is solved here (once). ``model``: the
    config's model when the caller has built it already (``make_model``)."""
    t0 = time.perf_counter()
    model, gains, task, q_nom, rcfg = parts(cfg, model)
    try:
        ref = task_reference(model, task, rcfg.L, q_nominal=q_nom)
    except ValueError as err:
        raise ConfigError(f"task: {err}") from None
    if isinstance(task, JointTask):
        task = task.with_tool(model)  # its tool path, for the figures
    return Run(model, gains, task, with_model_basis(model, ref, rcfg), rcfg, cfg, time.perf_counter() - t0)


# --- the library arguments of [tuning] and [montecarlo] ---------------------------------------

HORIZON_KEYS = ("horizon", "segment", "windows", "window_s", "skip_s")  # of tuning.objective.nominal_loss


def horizon(tcfg: dict) -> dict:
    """The training-horizon keys of [tuning] as keywords of ``tuning.objective.nominal_loss``."""
    return {k: tcfg[k] for k in HORIZON_KEYS}


def make_bounds(tcfg: dict, gains0):
    """``GainBounds`` of [tuning] (``tuning.params.make_bounds``); ``ConfigError`` naming the key."""
    from tuning import params

    try:
        return params.make_bounds(gains0, tcfg["bound_factor"], tcfg["lo"], tcfg["hi"])
    except ValueError as err:
        msg = str(err)
        raise ConfigError(f"tuning.{msg}" if msg.startswith(("lo.", "hi.")) else f"tuning bounds: {msg}") from None


def study_rcfg(rcfg: RolloutConfig, cfg: dict) -> RolloutConfig:
    """The loop choices of the sampled plants: ``rcfg`` with the study's plant flags
    ([montecarlo.plant]) over [plant]."""
    import dataclasses

    return dataclasses.replace(rcfg, plant=dataclasses.replace(rcfg.plant, **cfg["montecarlo"]["plant"]))


def montecarlo_setup(run: Run, cfg: dict):
    """(spec, rcfg) of the [montecarlo] uncertainty: the parsed distributions
    (``tuning.plants.parse_spec``) and the loop choices of the sampled plants (``study_rcfg``)."""
    from tuning import plants

    return plants.parse_spec(cfg["montecarlo"]["params"]), study_rcfg(run.rcfg, cfg)
