"""Tracking metrics in the paper's Table-1 form: end-effector error per axis, RMS and max, in mm,
and the tool-orientation error in mrad; for the whole task and, when a start-up ramp is given, for
the ramp and the steady part separately. And the loop's behaviour: whether it tracks, hunts in a
bounded limit cycle (its amplitude and frequency per joint) or diverges (``cycle_*``)."""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.dynamics import tool_pose, tool_position
from hydrojax.rollout import Trajectory, describe_trip, rollout_jit
from hydrojax.task import Reference


def tool_errors(model, traj: Trajectory, ref: Reference):
    """(K, 3) [m] tool position error p(q(t_{k+1})) − p_d(t_{k+1}) per period (world X, Y, Z).

    The forward kinematics runs in checkpointed batches of 1024 periods: a reverse-mode gradient
    recomputes each batch from q instead of keeping the intermediates of all K periods (278 MB
    of XLA temporaries on the full circle otherwise); the values are the same."""
    fk = jax.checkpoint(lambda q: tool_position(model, q))
    p = jax.lax.map(fk, traj.q, batch_size=1024)
    return p - ref.p_d[1:]


def rotation_error(R, R_d):
    """(3,) [rad] small-angle rotation vector taking R (3, 3) to the target R_d, world axes
    (vee of the skew part of R_d Rᵀ; exact to second order in the angle)."""
    E = R_d @ R.T
    return 0.5 * jnp.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])


def orientation_errors(model, traj: Trajectory, ref: Reference):
    """(K, 3) [rad] tool orientation error per period, rotation vector about world X, Y, Z.
    ``ref.R_d`` is (3, 3) (constant orientation) or (K+1, 3, 3) (per sample)."""
    R_d = ref.R_d
    if R_d.ndim == 2:
        f = jax.checkpoint(lambda q: rotation_error(tool_pose(model, q)[:3, :3], R_d))
        return jax.lax.map(f, traj.q, batch_size=1024)
    f = jax.checkpoint(lambda x: rotation_error(tool_pose(model, x[0])[:3, :3], x[1]))
    return jax.lax.map(f, (traj.q, R_d[1:]), batch_size=1024)


def pose_errors(model, traj: Trajectory, ref: Reference):
    """((K, 3) [m] position error, (K, 3) [rad] orientation error) from one forward kinematics per
    period (as ``tool_errors`` and ``orientation_errors``, checkpointed batches of 1024)."""
    const = ref.R_d.ndim == 2

    def one(x):
        q, R_d = x if not const else (x, ref.R_d)
        T = tool_pose(model, q)
        return T[:3, 3], rotation_error(T[:3, :3], R_d)

    xs = traj.q if const else (traj.q, ref.R_d[1:])
    p, r = jax.lax.map(jax.checkpoint(one), xs, batch_size=1024)
    return p - ref.p_d[1:], r


# host-side summaries call it compiled as one program: op by op it is ~50 small programs to compile
_pose_errors_jit = jax.jit(pose_errors)


# --- limit cycle or divergence ------------------------------------------------------------------
#
# A bounded oscillation of the joint error is a limit cycle (the valve hunting, stick-slip); a
# guard that trips (non-finite, pressure, speed, range, or the tracking error past ``e_guard``), an
# oscillation still doubling between the last two thirds of the run, or a run with the valves at their
# current limit half of it (an unstable loop held by the saturation) is a divergence. Measured
# on the true joint error e = q_d − q (no encoder noise), high-passed by subtracting its
# exponential mean over ``CYCLE_TAU_S`` (the task's own slow tracking error is no cycle), in the
# middle and the last third of the run: the half peak-to-peak amplitude there, and the frequency
# from the crossings of ± half the cycle threshold (a Schmitt trigger: quantisation and noise do
# not count). One accumulator (``cycle_init``, ``cycle_update``), scanned with the rollout by the
# Monte Carlo and over a stored trajectory by ``cycles``, so both report the same numbers.

CYCLE_TAU_S = 2.0  # [s] time constant of the mean subtracted (corner 0.08 Hz; cycles of interest: 0.3-5 Hz)
CYCLE_COUNTS = 5.0  # a cycle is at least this many encoder counts of amplitude (``cycle_threshold``)
GROWTH = 2.0  # a last-third amplitude this many times the middle third's (or the cycle threshold): still growing
SATURATED = 0.5  # a run with a valve at its current limit in this fraction of its periods or more is held by the
# limit, not by its gains: its oscillation is bounded by the saturation, it is no limit cycle of a stable loop


class CycleStats(NamedTuple):
    """Running statistics of the high-passed joint error (all (n,) [rad or m] unless noted)."""

    mean: jax.Array  # exponential mean of e
    hi_mid: jax.Array  # max of e − mean over the middle third
    lo_mid: jax.Array  # min over the middle third
    hi_late: jax.Array  # max over the last third
    lo_late: jax.Array  # min over the last third
    side: jax.Array  # Schmitt trigger state −1, 0, +1
    crossings: jax.Array  # (n,) int, trigger flips in the last third


def cycle_init(n: int, dtype) -> CycleStats:
    z = jnp.zeros(n, dtype)
    big = jnp.full(n, jnp.inf, dtype)
    return CycleStats(mean=z, hi_mid=-big, lo_mid=big, hi_late=-big, lo_late=big, side=z,
                      crossings=jnp.zeros(n, jnp.int32))


def cycle_threshold(model):
    """(n,) [rad or m] the smallest amplitude called a cycle: CYCLE_COUNTS encoder counts, a count
    taken as at least 1e-5 rad or m (the lift's 1 µm transducer sees cycles no tool point would:
    5 µm of lift is no hunting)."""
    res = model.nl.encoder_res
    return CYCLE_COUNTS * jnp.maximum(res, 1e-5)


def cycle_update(c: CycleStats, k, e, *, K: int, L: float, threshold) -> CycleStats:
    """The statistics after period k (0..K−1) with true joint error e (n,) [rad or m]."""
    mean = c.mean + (L / CYCLE_TAU_S) * (e - c.mean)
    x = e - mean
    mid = (k >= K // 3) & (k < 2 * K // 3)
    late = k >= 2 * K // 3
    h = 0.5 * threshold
    up = (x > h) & (c.side <= 0)
    down = (x < -h) & (c.side >= 0)
    side = jnp.where(up, 1.0, jnp.where(down, -1.0, c.side)).astype(c.side.dtype)
    flip = (up | down) & (c.side != 0) & late
    return CycleStats(
        mean=mean,
        hi_mid=jnp.where(mid, jnp.maximum(c.hi_mid, x), c.hi_mid), lo_mid=jnp.where(mid, jnp.minimum(c.lo_mid, x), c.lo_mid),
        hi_late=jnp.where(late, jnp.maximum(c.hi_late, x), c.hi_late),
        lo_late=jnp.where(late, jnp.minimum(c.lo_late, x), c.lo_late),
        side=side, crossings=c.crossings + flip.astype(jnp.int32))


@functools.partial(jax.jit, static_argnames=("L",))
def _cycles_of(threshold, e, L: float) -> CycleStats:
    K, n = e.shape
    step = lambda c, x: (cycle_update(c, x[0], x[1], K=K, L=L, threshold=threshold), None)  # noqa: E731
    return jax.lax.scan(step, cycle_init(n, e.dtype), (jnp.arange(K), e))[0]


def cycle_verdict(stats: CycleStats, K: int, L: float, *, threshold, diverged: bool, diverged_by, e_guard: float,
                  joint_names=None, saturated: int = 0) -> dict:
    """Host side: {"verdict": "tracks" | "limit cycle" | "diverged", "reason", "joints": {name:
    {"amplitude" [rad or m], "amplitude_counts", "frequency_hz", "growth"}} for every joint whose
    last-third amplitude is a cycle}. ``diverged``/``diverged_by``: the rollout's guard;
    ``saturated``: the periods (of K) with a valve at its current limit. The one rule of every
    command (docs/usage.md): diverged when a guard tripped, when a cycle still grows (its last-third
    amplitude more than ``GROWTH`` times the middle third's), or when the valves saturate in
    ``SATURATED`` of the run or more; else a limit cycle when a joint oscillates; else tracks.
    ``e_guard`` is kept for the callers (the guard itself trips in the rollout)."""
    st = jax.tree.map(np.asarray, stats)
    thr = np.asarray(threshold)
    n = thr.shape[0]
    names = joint_names or [f"J{j + 1}" for j in range(n)]
    amp = np.where(np.isfinite(st.hi_late - st.lo_late), 0.5 * (st.hi_late - st.lo_late), 0.0)
    amp_mid = np.where(np.isfinite(st.hi_mid - st.lo_mid), 0.5 * (st.hi_mid - st.lo_mid), 0.0)
    late_s = max(K - 2 * K // 3, 1) * L
    growth = amp / np.maximum(amp_mid, thr)
    joints = {names[j]: {"amplitude": float(amp[j]), "amplitude_counts": float(amp[j] / thr[j] * CYCLE_COUNTS),
                         "frequency_hz": float(st.crossings[j] / 2 / late_s), "growth": float(growth[j])}
              for j in range(n) if amp[j] >= thr[j] and st.crossings[j] >= 2}  # a full swing, not a drift
    if diverged:
        return {"verdict": "diverged", "reason": f"the {diverged_by} guard" if diverged_by else "a guard", "joints": joints}
    growing = [name for name, c in joints.items() if c["growth"] > GROWTH]
    if growing:
        g = max(joints[name]["growth"] for name in growing)
        return {"verdict": "diverged", "reason": f"oscillation still growing on {', '.join(growing)} (x{g:.3g} from the "
                f"middle to the last third of the run)", "joints": joints}
    if K and saturated >= SATURATED * K:
        return {"verdict": "diverged", "reason": f"valves at their current limit in {saturated / K:.0%} of the periods: "
                "the loop is held by the saturation, not by its gains", "joints": joints}
    if joints:
        return {"verdict": "limit cycle", "reason": f"bounded oscillation on {', '.join(joints)}", "joints": joints}
    return {"verdict": "tracks", "reason": None, "joints": {}}


def cycles(model, traj: Trajectory, q_d, rcfg) -> dict:
    """``cycle_verdict`` of a stored rollout (q_d (K+1, n) its reference)."""
    e = jnp.asarray(q_d[1:]) - traj.q
    thr = cycle_threshold(model)
    K = e.shape[0]
    st = _cycles_of(thr, e, float(rcfg.L))
    by = None if traj.tripped is None else describe_trip(traj.tripped, model.body.joint_names)
    saturated = int(np.asarray(traj.saturated).any(axis=1).sum())  # as table1's saturated_periods
    return cycle_verdict(st, K, float(rcfg.L), threshold=thr, diverged=bool(traj.diverged), diverged_by=by, e_guard=rcfg.e_guard, joint_names=list(model.body.joint_names),
                         saturated=saturated)


def _stats(e, axes):
    return {"rms": {a: float(r) for a, r in zip(axes, np.sqrt(np.mean(e**2, axis=0)))},
            "max": {a: float(m) for a, m in zip(axes, np.max(np.abs(e), axis=0))}}


def table1(model, traj: Trajectory, ref: Reference, ramp_s: float | None = None) -> dict:
    """Host-side summary: ``{"errors_mm": {"rms": {x,y,z}, "max": {x,y,z}, "rms_3d"},
    "orientation_mrad": {"rms": {rx,ry,rz}, "max": ...}, "joint_errors": ..., "phases": ...}``.

    Max is of |error|. Joint errors in rad (m for prismatic) per joint. Also the saturation
    count, the divergence flag and what tripped it ('diverged_by': guard and joints, e.g. "tracking
    error on j5_wrist_roll"); a diverged run reports errors as NaN (not as numbers).
    ramp_s: [s] length of the start-up ramp; when given (> 0), ``phases`` holds the same error
    summary for the ramp (t ≤ ramp_s) and the steady part (t > ramp_s) of the task.
    """
    e, r = (np.asarray(x) * 1e3 for x in _pose_errors_jit(model, traj, ref))
    return _summary(model, traj, ref, e, r, ramp_s)


def _summary(model, traj: Trajectory, ref: Reference, e, r, ramp_s):
    """``table1`` from the (K, 3) position errors e [mm] and orientation errors r [mrad]."""
    ej = np.asarray(traj.q - ref.q_d[1:])
    diverged = bool(traj.diverged)
    if diverged:
        e = np.full_like(e, np.nan)
        r = np.full_like(r, np.nan)
    axes, raxes = ("x", "y", "z"), ("rx", "ry", "rz")
    out = {
        "errors_mm": {**_stats(e, axes), "rms_3d": float(np.sqrt(np.mean(np.sum(e**2, axis=1))))},
        "orientation_mrad": _stats(r, raxes),
        "joint_errors": {
            "rms": [float(x) for x in np.sqrt(np.mean(ej**2, axis=0))],
            "max": [float(x) for x in np.max(np.abs(ej), axis=0)],
        },
        "saturated_periods": int(np.asarray(traj.saturated).any(axis=1).sum()),
        "periods": int(ej.shape[0]),
        "diverged": diverged,
        "diverged_at_s": None if not diverged else float(traj.diverged_at) * float(ref.t[1] - ref.t[0]),
        "diverged_by": None if traj.tripped is None else describe_trip(traj.tripped, model.body.joint_names),
    }
    if ramp_s:
        t = np.asarray(ref.t[1:])
        out["phases"] = {}
        for name, sel in (("ramp", t <= ramp_s), ("steady", t > ramp_s)):
            if sel.any():
                out["phases"][name] = {"t_s": [float(t[sel][0]), float(t[sel][-1])],
                                       "errors_mm": _stats(e[sel], axes), "orientation_mrad": _stats(r[sel], raxes)}
    return out


class Evaluation(NamedTuple):
    """One gain set on one plant and task (``evaluate``)."""

    table: dict  # ``table1``: Table-1 errors, orientation, phases, saturation, divergence; 'behaviour': ``cycles``
    traj: Trajectory  # the closed-loop rollout, K periods
    errors_mm: np.ndarray  # (K, 3) [mm] tool position error per period, world X, Y, Z
    compile_s: float  # [s] tracing and compiling the rollout (0 when it was compiled already)
    run_s: float  # [s] running it


def evaluate(model, gains, ref: Reference, rcfg, ramp_s: float | None = None, noise=None) -> Evaluation:
    """Roll out ``gains`` (``Gains``, (n,) each) on ``model`` along the task ``ref`` with the loop
    choices ``rcfg`` (``hydrojax.rollout.rollout_jit``; ``noise``: its optional (K, n) encoder
    noise; ``ref.ff``: the feed-forward basis) and summarise it (``table1``, with the ramp / steady phases when ``ramp_s`` > 0).
    Compile and run time are measured apart: the rollout is compiled ahead of time."""
    args = (model, gains, ref.q_d, rcfg, noise, ref.ff)
    t0 = time.perf_counter()
    compiled = rollout_jit.lower(*args).compile()
    t1 = time.perf_counter()
    traj = jax.block_until_ready(compiled(*args[:3], *args[4:]))
    t2 = time.perf_counter()
    e, r = (np.asarray(x) * 1e3 for x in _pose_errors_jit(model, traj, ref))  # once, for the table and errors_mm
    table = {**_summary(model, traj, ref, e, r, ramp_s), "behaviour": cycles(model, traj, ref.q_d, rcfg)}
    return Evaluation(table=table, traj=traj, errors_mm=e, compile_s=t1 - t0, run_s=t2 - t1)
