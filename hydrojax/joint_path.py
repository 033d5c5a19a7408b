"""A joint-space task: joint references from a CSV file (an identification experiment, a taught
trajectory), followed as they are, with no inverse kinematics.

CSV format: a header line ``t, q_1, ..., q_n`` (t [s] strictly increasing; q_j [rad or m], the
arm's joint order; or the joint names of the arm as column names), one sample per line; any
sample rate: the references are resampled at the control instants t_k = t_0 + k L by the
shape-preserving cubic Hermite interpolation of ``hydrojax.path.hermite`` (C¹, never beyond two
adjacent samples). No start-up ramp is added: the file must itself start at rest (the
excitation of ``hydrojax excite`` fades in and out). The tool targets of the ``Reference`` are
the forward kinematics of the joint references (position and orientation per sample), so the
Table-1 errors mean what they mean for a tool path.

Checks (``make_joint_reference``), each naming the CSV line: inside the joint limits, and at
joint speeds within ``hydrojax.path.SPEED_FRACTION`` of the no-load speed (the valve fully open).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.dynamics import tool_pose
from hydrojax.io.tables import read_rows
from hydrojax.path import (
    PathError,
    PathTask,
    check_joint_motion,
    hermite,
    make_path_reference,
    read_path_csv,
    segments_path,
)
from hydrojax.task import CircleTask, Reference, make_reference


@dataclasses.dataclass(frozen=True, eq=False)
class JointTask:
    """Joint references sampled in time: t (N,) [s]; q (N, n) [rad or m]; source: the file;
    rows: (N,) CSV line of each sample; p: (N, 3) [m] tool positions (``with_tool``; for figures)
    or None. ``ramp`` is 0: the references start at rest by themselves."""

    t: np.ndarray
    q: np.ndarray
    source: str = "joint references"
    rows: np.ndarray | None = None
    p: np.ndarray | None = None
    ramp: float = 0.0

    @property
    def duration(self) -> float:
        """[s] the references' time span."""
        return float(self.t[-1] - self.t[0])

    @property
    def centre(self) -> tuple:
        """(3,) [m] midpoint of the tool's bounding box (figures; the origin before ``with_tool``)."""
        return (0.0, 0.0, 0.0) if self.p is None else tuple(float(c) for c in 0.5 * (self.p.min(0) + self.p.max(0)))

    @property
    def plane(self) -> tuple:
        """Two orthonormal axes of the tool path's best-fit plane (figures)."""
        if self.p is None:
            return ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        _, _, vt = np.linalg.svd(self.p - self.p.mean(0), full_matrices=False)
        return tuple(tuple(float(x) for x in vt[i]) for i in range(2))

    def with_tool(self, model) -> "JointTask":
        """The task with its tool positions p (forward kinematics of q)."""
        q = jnp.asarray(self.q)
        p = np.asarray(jax.jit(jax.vmap(lambda x: tool_pose(model, x)[:3, 3]))(q))
        return dataclasses.replace(self, p=p)

    def where(self, i: int) -> str:
        row = int(self.rows[i]) if self.rows is not None else i + 1
        return f"{self.source}, line {row}"

    def describe(self) -> str:
        return f"joint references {self.source}: {self.q.shape[1]} joints, {self.duration:.1f} s"

    def summary(self) -> dict:
        return {"kind": "joints", "source": self.source, "duration_s": self.duration, "samples": int(self.t.shape[0])}


def read_joint_csv(path, n: int, joint_names=None) -> JointTask:
    """A ``JointTask`` from a CSV file (module doc) for an arm of n joints (their names
    ``joint_names`` (n,) also accepted as the column names when given); ``PathError`` naming the
    line if bad."""
    src, numbered = read_rows(path, PathError, "joint reference")
    if not numbered:
        raise PathError(f"{src}: empty file (expected a header line t, q_1, ..., q_{n})")
    head_line, header = numbered[0]
    header = [h.strip() for h in header]
    by_index = ["t"] + [f"q_{j + 1}" for j in range(n)]
    by_name = ["t"] + list(joint_names or by_index[1:])
    if header not in (by_index, by_name):
        raise PathError(f"{src}, line {head_line}: expected the columns {', '.join(by_index)} (or t and the joint "
                        f"names), got {', '.join(header)}")
    data, rows = [], []
    for line, row in numbered[1:]:
        if len(row) != n + 1:
            raise PathError(f"{src}, line {line}: {len(row)} fields, the header has {n + 1}")
        try:
            vals = [float(x) for x in row]
        except ValueError:
            raise PathError(f"{src}, line {line}: a value is not a number ({row})") from None
        if not all(math.isfinite(x) for x in vals):
            raise PathError(f"{src}, line {line}: every value must be finite")
        data.append(vals)
        rows.append(line)
    if len(data) < 2:
        raise PathError(f"{src}: joint references need at least 2 samples, got {len(data)}")
    data, rows = np.asarray(data), np.asarray(rows)
    bad = np.flatnonzero(~(np.diff(data[:, 0]) > 0))
    if bad.size:
        i = bad[0] + 1
        raise PathError(f"{src}, line {rows[i]}: time t = {data[i, 0]:g} s does not increase (time must be strictly "
                        "increasing)")
    return JointTask(t=data[:, 0], q=data[:, 1:], source=src, rows=rows)


def write_joint_csv(path, t, q, *, joint_names=None) -> str:
    """Write joint references t (K,) [s], q (K, n) [rad or m] as the CSV ``read_joint_csv`` reads
    (columns t, q_1..q_n)."""
    n = np.asarray(q).shape[1]
    with open(path, "w", newline="") as f:
        f.write(",".join(["t"] + [f"q_{j + 1}" for j in range(n)]) + "\n")
        for tk, qk in zip(np.asarray(t), np.asarray(q)):
            f.write(",".join(f"{x:.10g}" for x in (tk, *qk)) + "\n")
    return str(path)


@jax.jit
def _tool_frames(model, q_d):
    T = jax.vmap(lambda q: tool_pose(model, q))(q_d)
    return T[:, :3, 3], T[:, :3, :3]


def make_joint_reference(model, task: JointTask, L: float, *, dtype=jnp.float64) -> Reference:
    """The ``Reference`` of ``task`` at t_k = k L (k = 0..K, K = ⌊duration / L⌋): q_d resampled
    (module doc), p_d (K+1, 3) and R_d (K+1, 3, 3) its forward kinematics. ``PathError`` naming the
    first sample beyond a joint limit or too fast."""
    if not L > 0:
        raise ValueError(f"sampling time L must be > 0 s, got {L}")
    if task.q.shape[1] != model.n:
        raise PathError(f"{task.source}: {task.q.shape[1]} joints, the arm has {model.n}")
    K = int(math.floor(task.duration / L + 1e-9))
    t = np.arange(K + 1) * L
    qd = hermite(task.t, task.q, task.t[0] + t)
    src = np.clip(np.searchsorted(task.t, task.t[0] + t, side="right") - 1, 0, len(task.t) - 1)
    check_joint_motion(model, qd, L, where=lambda k: f"{task.where(src[k])} (t = {t[k]:.3f} s)")
    q_d = jnp.asarray(qd, dtype)
    p_d, R_d = _tool_frames(model, q_d)
    return Reference(t=jnp.asarray(t, dtype), p_d=p_d, R_d=R_d, q_d=q_d)


# --- any task: read from its files, sampled as a reference ------------------------------------

def read_task(n: int, *, joints=None, path=None, segments=None, start=None, ramp: float = 2.0):
    """The task its files give an arm of n joints: a ``JointTask`` of the CSV ``joints``
    (``read_joint_csv``), else a ``PathTask`` of the CSV ``path`` or of the ``segments`` from
    ``start`` (``hydrojax.path``), each with a start-up ``ramp`` [s]; None when none is given
    (the caller's circle). ``PathError`` (a ValueError) naming the file's line or the segment."""
    if joints:
        return read_joint_csv(joints, n)
    if path:
        return read_path_csv(path, ramp=ramp)
    if segments:
        return segments_path(start, segments, ramp=ramp)
    return None


def task_reference(model, task: CircleTask | PathTask | JointTask, L: float, *, q_nominal) -> Reference:
    """The ``Reference`` of any task at the control period L [s]: a circle's or a tool path's
    (inverse kinematics from ``q_nominal`` (n,), solved and checked) or joint references' (in the
    dtype of ``q_nominal``)."""
    if isinstance(task, JointTask):
        return make_joint_reference(model, task, L, dtype=jnp.asarray(q_nominal).dtype)
    if isinstance(task, PathTask):
        return make_path_reference(model, task, L, q_nominal=q_nominal)
    return make_reference(model, task, L, q_nominal=q_nominal)
