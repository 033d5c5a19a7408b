"""Any tool path as the task: a sampled path from a CSV file, or lines and arcs with a speed.

A ``PathTask`` holds the tool path as samples in path time (any sample rate): t (N,) [s],
p (N, 3) [m] and optionally roll, pitch, yaw (N, 3) [rad] (tool orientation R = Rz(yaw) Ry(pitch)
Rx(roll), base axes; without them the orientation is held at that of q_nominal, as for the circle).
``make_path_reference`` turns it into the same ``Reference`` as the circle's ``make_reference``:

  1. start from rest: the clock t_k = k L is mapped to path time with the circle's quintic ramp
     (``hydrojax.task.ramp_time``), so the tool starts at rest exactly on the path and the path
     itself is unchanged (the run lasts ramp/2 longer than the path);
  2. resampling: the path is interpolated at those path times by shape-preserving piecewise
     cubic Hermite interpolation (PCHIP: C¹, so a coarse CSV gives no velocity jumps at its
     samples, and never beyond the box of the two samples it joins, however unevenly they are
     spaced), checked to stay within 5 % of a segment's length (or 1 mm) of the straight segment
     between its samples;
  3. inverse kinematics by ``hydrojax.task.solve_ik`` (per-sample orientation when given);
  4. checks: every reference sample within 1 µm of its target (reach), inside the joint
     limits, and at joint speeds within 0.8 × the no-load speed (the valve fully open); the error
     names the first bad sample and the CSV line or segment it comes from. Angles beyond 2π in a
     CSV are refused as a likely slip into degrees.

CSV format: a header line naming the columns t, x, y, z (any order, extra columns refused),
optionally roll, pitch, yaw; one sample per line, time strictly increasing. Errors name the line.

Segments (``segments_path``): from a start point, a list of ``{line = [x, y, z], speed = v}``
(straight to the point) and ``{arc = [cx, cy, cz], angle = deg, speed = v, normal = [0, 0, 1]}``
(about the centre by ``angle`` degrees, right-handed about ``normal``), each at ``speed`` [m/s].
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.dynamics import tool_pose
from hydrojax.hydraulics import no_load_speed
from hydrojax.io.tables import read_rows, row_numbers
from hydrojax.task import Reference, path_distances, ramp_time, solve_ik

REQUIRED = ("t", "x", "y", "z")
ORIENTATION = ("roll", "pitch", "yaw")


class PathError(ValueError):
    """A tool path hydrojax cannot follow; the message names the file and line or segment."""


@dataclasses.dataclass(frozen=True, eq=False)
class PathTask:
    """A tool path sampled in path time.

    t: (N,) [s] strictly increasing; p: (N, 3) [m] tool positions, base frame; rpy: (N, 3) [rad]
    roll, pitch, yaw or None (orientation of q_nominal held); ramp: [s] start-up ramp;
    source: file or description, for messages; rows: (N,) int, the CSV line (or segment number)
    of each sample; row_kind: 'line' or 'segment'.
    """

    t: np.ndarray
    p: np.ndarray
    rpy: np.ndarray | None = None
    ramp: float = 2.0
    source: str = "path"
    rows: np.ndarray | None = None
    row_kind: str = "line"

    def __post_init__(self):
        if not self.ramp >= 0:
            raise PathError(f"{self.source}: ramp must be >= 0 s, got {self.ramp}")
        if self.t.shape[0] < 2:
            raise PathError(f"{self.source}: a path needs at least 2 samples, got {self.t.shape[0]}")

    @property
    def duration(self) -> float:
        """[s] run time: the path's time span plus ramp/2 (the start from rest)."""
        return float(self.t[-1] - self.t[0]) + self.ramp / 2

    @property
    def centre(self) -> tuple:
        """(3,) [m] midpoint of the path's bounding box (for figures)."""
        return tuple(float(c) for c in 0.5 * (self.p.min(0) + self.p.max(0)))

    @property
    def plane(self) -> tuple:
        """Two orthonormal axes of the path's best-fit plane (principal axes; for figures)."""
        d = self.p - self.p.mean(0)
        _, _, vt = np.linalg.svd(d, full_matrices=False)
        return tuple(tuple(float(x) for x in vt[i]) for i in range(2))

    def length(self) -> float:
        """[m] length of the polyline through the samples."""
        return float(np.sum(np.linalg.norm(np.diff(self.p, axis=0), axis=1)))

    def where(self, i: int) -> str:
        """Where sample i comes from, for error messages."""
        row = int(self.rows[i]) if self.rows is not None else i + 1
        return f"{self.source}, {self.row_kind} {row}"

    def describe(self) -> str:
        return (f"path {self.source}: {self.length() * 1e3:.0f} mm in {self.duration:.1f} s "
                f"(mean speed {self.length() / max(self.duration - self.ramp / 2, 1e-12) * 1e3:.1f} mm/s)")

    def summary(self) -> dict:
        return {"kind": "path", "source": self.source, "length_m": self.length(), "duration_s": self.duration,
                "samples": int(self.t.shape[0]), "orientation": "per sample" if self.rpy is not None else "held"}


MAX_COORD = 50.0  # [m] a tool point this far from the base is no arm's workspace (a length in mm)


def read_path_csv(path, ramp: float = 2.0) -> PathTask:
    """A ``PathTask`` from a CSV file (see the module doc); ``PathError`` naming the line if bad."""
    src, numbered = read_rows(path, PathError, "path", byte_line=False)
    if not numbered:
        raise PathError(f"{src}: empty file (expected a header line with columns t, x, y, z)")
    head_line, header = numbered[0]
    header = [h.strip() for h in header]
    allowed = REQUIRED + ORIENTATION
    unknown = [h for h in header if h not in allowed]
    if unknown:
        raise PathError(f"{src}, line {head_line}: unknown columns {unknown} (allowed: {', '.join(allowed)})")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise PathError(f"{src}, line {head_line}: repeated columns {dup}")
    missing = [h for h in REQUIRED if h not in header]
    if missing:
        raise PathError(f"{src}, line {head_line}: missing columns {missing} (need t, x, y, z)")
    rot = [h for h in ORIENTATION if h in header]
    if rot and len(rot) != 3:
        raise PathError(f"{src}, line {head_line}: orientation needs all of roll, pitch, yaw, got only {rot}")
    cols = REQUIRED + (ORIENTATION if rot else ())
    idx = [header.index(c) for c in cols]
    data, rows = [], []
    for line, row in numbered[1:]:
        data.append(row_numbers(src, line, row, len(header), zip(cols, idx), PathError,
                                not_number="{where}: column {name} is not a number ({value})",
                                not_finite="{where}: column {name} is {value} (every value must be finite)"))
        rows.append(line)
    if len(data) < 2:
        raise PathError(f"{src}: a path needs at least 2 samples, got {len(data)}")
    data = np.asarray(data)
    rows = np.asarray(rows)
    t = data[:, 0]
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if bad.size:
        i = bad[0] + 1
        raise PathError(f"{src}, line {rows[i]}: time t = {t[i]:g} s does not increase "
                        f"(previous sample t = {t[i - 1]:g} s); time must be strictly increasing")
    far = np.flatnonzero(np.any(np.abs(data[:, 1:4]) > MAX_COORD, axis=1))
    if far.size:
        i = far[0]
        raise PathError(f"{src}, line {rows[i]}: x, y, z {data[i, 1:4].round(4).tolist()} m: farther than any arm "
                        f"reaches (> {MAX_COORD:g} m from the base): positions are in m (mm given?)")
    if rot:
        big = np.flatnonzero(np.any(np.abs(data[:, 4:7]) > 2 * np.pi, axis=1))
        if big.size:
            i = big[0]
            raise PathError(f"{src}, line {rows[i]}: roll, pitch, yaw {data[i, 4:7].round(4).tolist()} beyond 2 pi: "
                            "angles are in radians (degrees given?)")
    rpy = np.unwrap(data[:, 4:7], axis=0) if rot else None
    return PathTask(t=t, p=data[:, 1:4], rpy=rpy, ramp=ramp, source=src, rows=rows, row_kind="line")


def segments_path(start, segments, ramp: float = 2.0, *, dt: float = 1e-2, source: str = "task.segments") -> PathTask:
    """A ``PathTask`` from a start point (3,) [m] and line / arc segments (module doc), sampled
    every ``dt`` seconds of path time (and at every segment end). ``PathError`` names the segment."""
    p0 = _vec3(start, f"{source}: start")
    ts, ps, rows = [np.zeros(1)], [p0[None]], [np.ones(1, int)]
    t_end = 0.0
    for i, seg in enumerate(segments):
        where = f"{source}[{i}] (segment {i + 1})"
        if not isinstance(seg, dict):
            raise PathError(f"{where}: expected a table {{line = [x, y, z], speed = v}} or {{arc = [cx, cy, cz], angle = deg, speed = v}}, got {seg!r}")
        kinds = [k for k in ("line", "arc") if k in seg]
        if len(kinds) != 1:
            raise PathError(f"{where}: exactly one of 'line' or 'arc' is needed, got keys {sorted(seg)}")
        allowed = {"line", "speed"} if kinds == ["line"] else {"arc", "angle", "speed", "normal"}
        unknown = set(seg) - allowed
        if unknown:
            raise PathError(f"{where}: unknown keys {sorted(unknown)} (allowed: {sorted(allowed)})")
        speed = seg.get("speed")
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not speed > 0 or not math.isfinite(speed):
            raise PathError(f"{where}.speed: expected a tool speed > 0 m/s, got {speed!r}")
        if kinds == ["line"]:
            p1 = _vec3(seg["line"], f"{where}.line")
            length = float(np.linalg.norm(p1 - p0))
            if length == 0:
                raise PathError(f"{where}: line of zero length (the end point is the current point)")
            curve = lambda s, p0=p0, p1=p1: p0 + s[:, None] * (p1 - p0)
        else:
            c = _vec3(seg["arc"], f"{where}.arc")
            angle = seg.get("angle")
            if isinstance(angle, bool) or not isinstance(angle, (int, float)) or angle == 0 or not math.isfinite(angle):
                raise PathError(f"{where}.angle: expected a non-zero angle [deg], got {angle!r}")
            nrm = _vec3(seg.get("normal", [0.0, 0.0, 1.0]), f"{where}.normal")
            if np.linalg.norm(nrm) == 0:
                raise PathError(f"{where}.normal: must be non-zero")
            nrm = nrm / np.linalg.norm(nrm)
            r0 = p0 - c
            if abs(r0 @ nrm) > 1e-9 * max(1.0, np.linalg.norm(r0)) or np.linalg.norm(r0) == 0:
                raise PathError(f"{where}: the current point {p0.tolist()} is not in the arc's plane through "
                                f"{c.tolist()} normal to {nrm.tolist()} (or is its centre)")
            th = math.radians(angle)
            length = abs(th) * float(np.linalg.norm(r0))
            w = np.cross(nrm, r0)

            def curve(s, c=c, r0=r0, w=w, th=th):
                a = th * s[:, None]
                return c + np.cos(a) * r0 + np.sin(a) * w

        T = length / speed
        m = max(1, int(math.ceil(T / dt)))
        s = np.arange(1, m + 1) / m
        pts = curve(s)
        ts.append(t_end + s * T)
        ps.append(pts)
        rows.append(np.full(m, i + 1))
        t_end += T
        p0 = pts[-1]
    if not segments:
        raise PathError(f"{source}: no segments")
    return PathTask(t=np.concatenate(ts), p=np.concatenate(ps), ramp=ramp, source=source,
                    rows=np.concatenate(rows), row_kind="segment")


def _vec3(x, where):
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise PathError(f"{where}: expected 3 numbers [m], got {x!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise PathError(f"{where}: expected 3 finite numbers [m], got {x!r}")
    return v


def hermite(t, y, s):
    """Shape-preserving piecewise cubic Hermite interpolation (PCHIP, Fritsch & Carlson 1980) of
    samples y (N, d) at t (N,) onto s (M,), each coordinate apart; C¹ and exact at the samples and
    on straight lines at constant speed. Tangents: the weighted harmonic mean of the two adjacent
    secants where they have the same sign, 0 where a coordinate turns (an extremum), the secant at
    the ends. So every coordinate stays between its two adjacent samples: the curve never leaves
    the box of the two samples it joins, however unevenly they are spaced in time (a plain
    finite-difference tangent overshoots by the ratio of adjacent intervals). s outside
    [t_0, t_N-1] is clamped. Returns (M, d)."""
    t, y, s = np.asarray(t, float), np.asarray(y, float), np.clip(np.asarray(s, float), t[0], t[-1])
    h = np.diff(t)
    d = np.diff(y, axis=0) / h[:, None]
    m = np.empty_like(y)
    m[0], m[-1] = d[0], d[-1]
    if len(t) > 2:
        h0, h1 = h[:-1, None], h[1:, None]
        w1, w2 = 2 * h1 + h0, h1 + 2 * h0
        same = d[:-1] * d[1:] > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = (w1 + w2) / (w1 / d[:-1] + w2 / d[1:])
        m[1:-1] = np.where(same, hm, 0.0)
    i = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 2)
    hi = h[i][:, None]
    x = ((s - t[i]) / h[i])[:, None]
    h00, h10, h01, h11 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2, x**3 - x**2
    return h00 * y[i] + h10 * hi * m[i] + h01 * y[i + 1] + h11 * hi * m[i + 1]


#: how far the resampled path may stray from the straight segment between the two samples it joins:
#: this fraction of the segment's length, or PATH_TOL_M, whichever is larger (a circle sampled every
#: 10 degrees has its arcs 0.2 % of a chord off it; more means the samples do not say the shape)
PATH_TOL_FRACTION = 0.05
PATH_TOL_M = 1e-3
#: fraction of a joint's no-load speed (the valve fully open) a reference may ask for
SPEED_FRACTION = 0.8


def _segment_distances(p, a, b):
    """(M,) distance of points p (M, 3) from the segments a (M, 3) → b (M, 3)."""
    ab = b - a
    L2 = np.sum(ab * ab, axis=1)
    u = np.clip(np.sum((p - a) * ab, axis=1) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[:, None] * ab), axis=1)


def rpy_matrix(rpy):
    """(..., 3) [rad] roll, pitch, yaw → (..., 3, 3) rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (np.asarray(rpy)[..., i] for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def sample_times(task: PathTask, L: float):
    """Clock t_k = k L (K+1,) [s] and the path time s_k (K+1,) [s] reached at each (ramped start)."""
    if not L > 0:
        raise ValueError(f"sampling time L must be > 0 s, got {L}")
    K = int(math.floor(task.duration / L + 1e-9))  # the last sample on the path, not past its end
    t = np.arange(K + 1) * L
    return t, task.t[0] + np.asarray(ramp_time(t, task.ramp))


def make_path_reference(model, task: PathTask, L: float, *, q_nominal) -> Reference:
    """Resample the path at t_k = k L, solve the IK and check it (module doc); the ``Reference``
    of ``hydrojax.task.make_reference``, R_d (K+1, 3, 3) when the path gives an orientation.

    q_nominal: (n,) posture near the path (IK start and null-space pull; its tool orientation is
    held when the path has none). Raises ``PathError`` naming the first unreachable sample or the
    first sample beyond a joint limit, with its CSV line or segment.
    """
    q_nominal = jnp.asarray(q_nominal)
    dtype = q_nominal.dtype
    t, s = sample_times(task, L)
    p_d = hermite(task.t, task.p, s)
    if task.rpy is not None:
        R_d = jnp.asarray(rpy_matrix(hermite(task.t, task.rpy, s)), dtype)
    else:
        R_d = tool_pose(model, q_nominal)[:3, :3]
    # the sample each reference instant comes from (the last one at or before its path time)
    src = np.clip(np.searchsorted(task.t, s, side="right") - 1, 0, len(task.t) - 1)
    seg = np.minimum(src, len(task.t) - 2)
    a, b = task.p[seg], task.p[seg + 1]
    off = _segment_distances(np.asarray(p_d), a, b)
    allowed = np.maximum(PATH_TOL_FRACTION * np.linalg.norm(b - a, axis=1), PATH_TOL_M)
    bad = np.flatnonzero(off > allowed * (1 + 1e-9))
    if bad.size:
        k = bad[0]
        raise PathError(f"{task.where(src[k])} (path t = {s[k]:.3f} s): the resampled path leaves the straight segment "
                        f"to the next sample by {off[k] * 1e3:.3g} mm (> {allowed[k] * 1e3:.3g} mm): sample the path "
                        "more densely there")
    p_d = jnp.asarray(p_d, dtype)
    q_d = solve_ik(model, p_d, R_d, q0=q_nominal)
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    dist = np.asarray(path_distances(model, q_d, p_d))
    bad = np.flatnonzero(~(dist <= tol))
    if bad.size:
        k = bad[0]
        raise PathError(f"{task.where(src[k])} (path t = {s[k]:.3f} s): tool target {np.asarray(p_d[k]).round(4).tolist()} m "
                        f"is out of reach: the inverse kinematics misses it by {dist[k] * 1e3:.3g} mm "
                        f"(> {tol * 1e3:g} mm); {bad.size} of {len(dist)} reference samples miss")
    if task.rpy is not None:
        rot = np.asarray(_orientation_errors(model, q_d, R_d))
        bad = np.flatnonzero(~(rot <= 1e-6 if dtype == jnp.float64 else rot <= 1e-3))
        if bad.size:
            k = bad[0]
            raise PathError(f"{task.where(src[k])} (path t = {s[k]:.3f} s): tool orientation out of reach "
                            f"(misses by {np.degrees(rot[k]):.3g} deg)")
    check_joint_motion(model, np.asarray(q_d), L, where=lambda k: f"{task.where(src[k])} (path t = {s[k]:.3f} s)")
    return Reference(t=jnp.asarray(t, dtype), p_d=p_d, R_d=R_d, q_d=q_d)


def check_joint_motion(model, qd, L: float, *, where) -> None:
    """``PathError`` naming ``where(k)`` (the line or segment of reference row k) when a row of the
    joint references qd (K+1, n) is outside a joint's limits, or a period's speed |Δq|/L is above
    ``SPEED_FRACTION`` × the joint's no-load speed."""
    body = model.body
    lo, hi = np.asarray(body.q_min), np.asarray(body.q_max)
    out = (qd < lo) | (qd > hi)
    if out.any():
        k = int(np.flatnonzero(out.any(1))[0])
        j = int(np.flatnonzero(out[k])[0])
        raise PathError(f"{where(k)}: joint {body.joint_names[j]} would reach "
                        f"{qd[k, j]:.4g}, outside its limits [{lo[j]:.4g}, {hi[j]:.4g}]")
    v_max = SPEED_FRACTION * np.asarray(no_load_speed(model.hyd))
    speed = np.abs(np.diff(qd, axis=0)) / L
    fast = speed > v_max
    if fast.any():
        k = int(np.flatnonzero(fast.any(1))[0])
        j = int(np.flatnonzero(fast[k])[0])
        raise PathError(f"{where(k)}: joint {body.joint_names[j]} would have to move at "
                        f"{speed[k, j]:.3g} (rad or m)/s, above {SPEED_FRACTION:g} x its no-load speed {v_max[j] / SPEED_FRACTION:.3g}: "
                        "slow the path down there")


@jax.jit
def _orientation_errors(model, q_d, R_d):
    """(K,) [rad] rotation angle between the tool orientation at q_d (K, n) and R_d (K, 3, 3)."""

    def one(q, R):
        E = R @ tool_pose(model, q)[:3, :3].T
        return jnp.arccos(jnp.clip((jnp.trace(E) - 1) / 2, -1.0, 1.0))

    return jax.vmap(one)(q_d, R_d)


def write_path_csv(path, task: PathTask, every: int = 1) -> str:
    """Write a ``PathTask``'s samples (every ``every``-th, and the last) as a path CSV."""
    idx = np.unique(np.r_[np.arange(0, len(task.t), every), len(task.t) - 1])
    cols = ["t", "x", "y", "z"] + (list(ORIENTATION) if task.rpy is not None else [])
    data = np.column_stack([task.t, task.p] + ([task.rpy] if task.rpy is not None else []))[idx]
    with open(path, "w", newline="") as f:
        f.write(",".join(cols) + "\n")
        for row in data:
            f.write(",".join(f"{x:.9g}" for x in row) + "\n")
    return str(path)
