"""The paper's task (section 5): a circle followed by the tool, turned into joint references.

The circle: centre c (3,) [m], radius r [m], in the plane spanned by two orthonormal axes
(default the horizontal XY plane), swept at ``speed`` [deg/s] about its centre (paper: 5 deg/s,
one revolution in 72 s), tool orientation held at its value at the start. The sweep starts at
rest: the angular speed ramps up smoothly (C², quintic smoothstep) over ``ramp`` seconds, so the
arm starts at rest exactly on the path with no start-up transient; the path itself is unchanged.

Inverse kinematics (``solve_ik``) runs once, before the rollout, as a ``lax.scan`` over the
control instants with warm starts: Gauss-Newton steps with the Jacobian pseudo-inverse on the
6-D pose error, and a pull toward a nominal posture in the Jacobian's null space (the arm is
redundant: lift + three pitch joints in the vertical plane).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import spatial
from hydrojax.dynamics import tool_jacobian, tool_pose


@dataclasses.dataclass(frozen=True)
class CircleTask:
    """centre: (3,) [m]; radius [m]; speed [deg/s]; revolutions; ramp [s]; plane: two (3,) axes."""

    centre: tuple = (2.0, 0.0, 0.5)
    radius: float = 0.3
    speed: float = 5.0
    revolutions: float = 1.0
    ramp: float = 2.0
    plane: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))

    def __post_init__(self):
        if not self.radius > 0:
            raise ValueError(f"task.radius must be > 0 m, got {self.radius}")
        if not self.speed > 0:
            raise ValueError(f"task.speed must be > 0 deg/s, got {self.speed}")
        if not self.revolutions > 0:
            raise ValueError(f"task.revolutions must be > 0, got {self.revolutions}")
        if not self.ramp >= 0:
            raise ValueError(f"task.ramp must be >= 0 s, got {self.ramp}")
        a, b = (np.asarray(x, float) for x in self.plane)
        if abs(np.linalg.norm(a) - 1) > 1e-9 or abs(np.linalg.norm(b) - 1) > 1e-9 or abs(a @ b) > 1e-9:
            raise ValueError(f"task.plane must be two orthonormal axes, got {self.plane}")

    @property
    def duration(self) -> float:
        """[s] time to sweep ``revolutions`` turns, ramp included (the ramp costs ramp/2)."""
        return 360.0 * self.revolutions / self.speed + self.ramp / 2

    @classmethod
    def for_duration(cls, seconds: float, **fields) -> "CircleTask":
        """The task of ``fields`` (speed, ramp, ...: the defaults otherwise) cut to last
        ``seconds`` in all, ramp included (``revolutions_for``)."""
        speed = fields.get("speed", cls.speed)
        ramp = fields.get("ramp", cls.ramp)
        return cls(**{**fields, "revolutions": revolutions_for(seconds, speed, ramp)})

    def describe(self) -> str:
        """One line for the command output."""
        return f"circle r = {self.radius * 1e3:g} mm at {self.speed:g} deg/s, {self.duration:.1f} s"

    def summary(self) -> dict:
        """The task for results.json."""
        return {"kind": "circle", "centre_m": list(self.centre), "radius_m": self.radius,
                "speed_deg_s": self.speed, "duration_s": self.duration}


def revolutions_for(seconds: float, speed: float = CircleTask.speed, ramp: float = 0.0) -> float:
    """Revolutions of a circle at ``speed`` [deg/s] whose ``CircleTask.duration`` is ``seconds``
    with a start-up ramp of ``ramp`` [s] (ramp = 0: ``seconds`` of steady sweep). ValueError when
    the ramp alone takes that long."""
    sweep = seconds - ramp / 2
    if not sweep > 0:
        raise ValueError(f"a circle of {seconds} s leaves no time to sweep after a ramp of {ramp} s "
                         f"(which takes {ramp / 2} s of path time)")
    return sweep * speed / 360.0


class Reference(NamedTuple):
    """Reference sampled at the control instants t_k = k L, k = 0..K.

    t: (K+1,) [s]; p_d: (K+1, 3) [m] target tool positions; R_d: (3, 3) target tool orientation,
    or (K+1, 3, 3) one per sample on a path whose orientation varies (``hydrojax.path``);
    q_d: (K+1, n) [rad or m] joint references from inverse kinematics.
    ff: None, or (K, n) the feed-forward basis of each period (``hydrojax.controllers.feedforward``,
    computed on the nominal plant), which a run on a sampled plant or a window passes on.
    """

    t: jax.Array
    p_d: jax.Array
    R_d: jax.Array
    q_d: jax.Array
    ff: jax.Array | None = None


def ramp_time(t, ramp: float):
    """(K,) [s] → (K,) [s] path time of a start from rest: its rate rises from 0 to 1 over ``ramp``
    seconds as the quintic smoothstep 10s³ − 15s⁴ + 6s⁵ (C², s = t / ramp), then stays 1, so the
    path time lags the clock by ramp/2 after the ramp. ramp = 0: the clock itself."""
    if ramp == 0:
        return t
    s = jnp.clip(t / ramp, 0.0, 1.0)
    ramp_int = ramp * (2.5 * s**4 - 3 * s**5 + s**6)  # ∫ smoothstep5
    return jnp.where(t < ramp, ramp_int, t - ramp / 2)


def sweep_angle(task: CircleTask, t):
    """(K,) [s] → (K,) [rad] angle swept about the centre, at rest at t = 0 (smooth ramp)."""
    return np.deg2rad(task.speed) * ramp_time(t, task.ramp)


def circle_points(task: CircleTask, t):
    """(K,) [s] → (K, 3) [m] tool targets; the circle starts at centre + radius·plane[0]."""
    th = sweep_angle(task, t)
    a, b = (jnp.asarray(x, dtype=th.dtype) for x in task.plane)
    c = jnp.asarray(task.centre, dtype=th.dtype)
    return c + task.radius * (jnp.cos(th)[:, None] * a + jnp.sin(th)[:, None] * b)


def _pose_error(T, p_d, R_d):
    """(6,) [m; rad] error of pose T (4, 4) to the target (p_d, R_d), world axes."""
    R = T[:3, :3]
    E = spatial.mm(R_d, R.T)  # rotation taking the current orientation to the target
    rot = 0.5 * jnp.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return jnp.concatenate([p_d - T[:3, 3], rot])


def _ik_point(model, q, p_d, R_d, q_nominal, iterations, posture_gain):
    def body(q, _):
        e = _pose_error(tool_pose(model, q), p_d, R_d)
        J = tool_jacobian(model, q)
        Jp = jnp.linalg.pinv(J, rtol=1e-9)
        null = jnp.eye(q.shape[0], dtype=q.dtype) - Jp @ J
        return q + Jp @ e + posture_gain * (null @ (q_nominal - q)), None

    return jax.lax.scan(body, q, None, length=iterations)[0]


@jax.jit
def _solve_ik(model, q0, p_d, R_d, q_nominal, posture_gain):
    if R_d.ndim == 2:  # one orientation for the whole path (the circle): R_d is a constant
        q_start = _ik_point(model, q0, p_d[0], R_d, q_nominal, 50, posture_gain)

        def step(q, p):
            q = _ik_point(model, q, p, R_d, q_nominal, 3, posture_gain)
            return q, q

        return jax.lax.scan(step, q_start, p_d)[1]
    q_start = _ik_point(model, q0, p_d[0], R_d[0], q_nominal, 50, posture_gain)

    def step_r(q, x):
        q = _ik_point(model, q, *x, q_nominal, 3, posture_gain)
        return q, q

    return jax.lax.scan(step_r, q_start, (p_d, R_d))[1]


def solve_ik(model, p_d, R_d, *, q0, q_nominal=None, posture_gain=0.05):
    """Joint references for tool targets p_d (K, 3) [m] at orientation R_d: (3, 3) constant or
    (K, 3, 3) one per target.

    q0: (n,) initial guess for the first point; q_nominal: (n,) posture pulled toward in the null
    space (default q0). Returns q_d: (K, n).
    """
    q_nominal = q0 if q_nominal is None else q_nominal
    return _solve_ik(model, q0, p_d, R_d, jnp.asarray(q_nominal, dtype=p_d.dtype), posture_gain)


def make_reference(model, task: CircleTask, L: float, *, q_nominal) -> Reference:
    """Sample the circle at t_k = k L for one sweep, solve the IK, and return the ``Reference``.

    q_nominal: (n,) joint configuration with the tool near the circle's centre; its tool
    orientation is the constant target orientation. Raises ValueError if the IK misses the path
    by more than 1 µm (unreachable circle, joint limits ignored here but checked below).
    """
    if not L > 0:
        raise ValueError(f"sampling time L must be > 0 s, got {L}")
    q_nominal = jnp.asarray(q_nominal)
    dtype = q_nominal.dtype
    K = int(round(task.duration / L))
    t, p_d, R_d = _targets(model, task, K, jnp.asarray(L, dtype), q_nominal)
    q_d = solve_ik(model, p_d, R_d, q0=q_nominal)
    ref = Reference(t=t, p_d=p_d, R_d=R_d, q_d=q_d)
    err = ik_residual(model, ref)
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    if not np.isfinite(err) or err > tol:
        raise ValueError(
            f"inverse kinematics misses the circle by {err * 1e3:.3g} mm (> {tol * 1e3:g} mm): "
            "is it reachable from q_nominal?"
        )
    body = model.body if hasattr(model, "body") else model
    lo, hi = np.asarray(body.q_min), np.asarray(body.q_max)
    qd = np.asarray(q_d)
    bad = np.where((qd.min(0) < lo) | (qd.max(0) > hi))[0]
    if bad.size:
        names = [body.joint_names[i] for i in bad]
        raise ValueError(f"joint references leave the joint limits of {names}")
    return ref


def ik_residual(model, ref: Reference) -> float:
    """Max distance [m] between FK of the joint references and the target path."""
    return float(_max_path_distance(model, ref.q_d, ref.p_d))


# compiled as one program each: run op by op, these two would dominate the set-up
@jax.jit
def path_distances(model, q_d, p_d):
    """(K,) [m] distance of the tool at q_d (K, n) from the targets p_d (K, 3), per sample."""
    p = jax.vmap(lambda q: tool_pose(model, q)[:3, 3])(q_d)
    return jnp.linalg.norm(p - p_d, axis=1)


@jax.jit
def _max_path_distance(model, q_d, p_d):
    return jnp.max(path_distances(model, q_d, p_d))


@functools.partial(jax.jit, static_argnames=("task", "K"))  # jax < 0.7 has no jax.jit(**kw) decorator form
def _targets(model, task: CircleTask, K: int, L, q_nominal):
    """t (K+1,) [s], p_d (K+1, 3) [m] circle targets, R_d (3, 3) target tool orientation."""
    t = jnp.arange(K + 1, dtype=L.dtype) * L
    return t, circle_points(task, t), tool_pose(model, q_nominal)[:3, :3]
