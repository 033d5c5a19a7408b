"""Logged runs: the CSV a controller writes (or ``hydrojax simulate --log``), and its reader.

One row per control period k, at t_k = t_0 + k L:

    t, q_1..q_n, u_1..u_n[, P_L_1..P_L_n]

t [s]; q_j [rad or m] the joint position the controller measured at t_k; u_j [mA] the valve
current it commanded for the period [t_k, t_k+1) (before the amplifier's saturation); P_L_j [Pa]
the load pressure at t_k (optional: a real arm may have no pressure sensors). SI units throughout,
mA for the current. The sampling must be uniform (the period is the identification's L); the clock
may start anywhere (a controller's time since boot): ``read_log`` times the rows from the first.
"""

from __future__ import annotations

import os
import tempfile
from decimal import Decimal
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hydrojax.io.tables import read_rows, row_numbers


class LogError(ValueError):
    """A log hydrojax cannot use; the message names the file, column and row."""


class RunLog(NamedTuple):
    """t: (K,) [s]; q: (K, n) [rad or m]; u: (K, n) [mA]; P_L: (K, n) [Pa] or None; source: file;
    lines: (K,) the file's line number of each row (None: row k is line k + 2)."""

    t: np.ndarray
    q: np.ndarray
    u: np.ndarray
    P_L: np.ndarray | None
    source: str = "log"
    lines: np.ndarray | None = None

    def line(self, k: int) -> int:
        """The file's line number of row k."""
        return int(self.lines[k]) if self.lines is not None else int(k) + 2

    @property
    def n(self) -> int:
        return self.q.shape[1]

    @property
    def L(self) -> float:
        """[s] sampling period (uniform, checked by ``read_log``)."""
        return float((self.t[-1] - self.t[0]) / (len(self.t) - 1))


def columns(n: int, pressures: bool = True) -> list[str]:
    """The header of a log of n joints."""
    return (["t"] + [f"q_{j}" for j in range(1, n + 1)] + [f"u_{j}" for j in range(1, n + 1)]
            + ([f"P_L_{j}" for j in range(1, n + 1)] if pressures else []))


def write_log(path, t, q, u, P_L=None) -> str:
    """Write a log atomically (a temporary file in the same folder, then renamed).

    t: (K,) [s]; q, u: (K, n); P_L: (K, n) or None. Values with 17 significant digits (float64
    round trip)."""
    t, q, u = np.asarray(t, float), np.asarray(q, float), np.asarray(u, float)
    K, n = q.shape
    if t.shape != (K,) or u.shape != (K, n) or (P_L is not None and np.shape(P_L) != (K, n)):
        raise ValueError(f"write_log: shapes t {t.shape}, q {q.shape}, u {u.shape}, P_L {np.shape(P_L)} do not match")
    data = np.column_stack([t, q, u] + ([np.asarray(P_L, float)] if P_L is not None else []))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(",".join(columns(n, P_L is not None)) + "\n")
            np.savetxt(f, data, delimiter=",", fmt="%.17g")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return str(path)


def read_log(path, n: int | None = None, rtol_dt: float = 1e-6) -> RunLog:
    """Read and check a log (module doc). n: expected number of joints (None: from the header).

    Raises ``LogError`` naming the column (missing, unknown, NaN / not a number with its line),
    the joint count, or the line where the time is not uniformly increasing."""
    src, numbered = read_rows(path, LogError, "log")
    if not numbered:
        raise LogError(f"{src}: empty file (expected a header t, q_1..q_n, u_1..u_n[, P_L_1..P_L_n])")
    header = [h.strip() for h in numbered[0][1]]
    rows, row_lines = [r for _, r in numbered[1:]], [i for i, _ in numbered[1:]]
    if "t" not in header:
        raise LogError(f"{src}, line 1: missing column t")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise LogError(f"{src}, line 1: repeated columns {dup}")

    def joint_cols(prefix):
        js = []
        for h in header:
            if h.startswith(prefix) and h[len(prefix):].isdigit():
                js.append(int(h[len(prefix):]))
        return sorted(js)

    known = {"t"}
    nq, nu, nP = joint_cols("q_"), joint_cols("u_"), joint_cols("P_L_")
    for prefix, js in (("q_", nq), ("u_", nu), ("P_L_", nP)):
        known |= {f"{prefix}{j}" for j in js}
    unknown = [h for h in header if h not in known]
    if unknown:
        raise LogError(f"{src}, line 1: unknown columns {unknown} (expected t, q_1..q_n, u_1..u_n[, P_L_1..P_L_n])")
    n_log = max(nq + nu + nP, default=0)
    if n is None:
        n = n_log
    if n_log > n:
        raise LogError(f"{src}, line 1: the log has columns for {n_log} joints ({_last(header, n_log)}), the arm has {n}")
    if n == 0:
        raise LogError(f"{src}, line 1: missing columns q_1, u_1 (no joint columns)")
    for prefix, js, required in (("q_", nq, True), ("u_", nu, True), ("P_L_", nP, bool(nP))):
        missing = [f"{prefix}{j}" for j in range(1, n + 1) if j not in js]
        if required and missing:
            raise LogError(f"{src}, line 1: missing columns {missing} (the arm has {n} joints)")
    names = columns(n, bool(nP))
    idx = [header.index(c) for c in names]
    if not rows:
        raise LogError(f"{src}: no data rows")
    data = np.empty((len(rows), len(names)))
    for i, (line, row) in enumerate(zip(row_lines, rows)):
        data[i] = row_numbers(src, line, row, len(header), zip(names, idx), LogError,
                              not_number="{where}, column {name}: not a number ({value})",
                              not_finite="{where}, column {name}: {value} (values must be finite)")
    if len(rows) < 3:
        raise LogError(f"{src}: a log needs at least 3 rows, got {len(rows)}")
    # the clock from the first row, in exact decimal arithmetic: a controller's clock need not start
    # at 0 (seconds since boot or since 1970, where a float64 keeps too few digits of a 1 ms step)
    t0 = Decimal(rows[0][idx[0]].strip())
    data[:, 0] = t = np.array([float(Decimal(row[idx[0]].strip()) - t0) for row in rows])
    dt = np.diff(t)
    L = float(np.median(dt))  # the period most rows keep: a dropped or repeated row is then the one named
    bad = np.flatnonzero(~(np.abs(dt - L) <= rtol_dt * L + 1e-12)) if L > 0 else np.arange(len(dt))
    if bad.size:
        i = bad[0] + 1
        gap = dt[i - 1] / L if L > 0 else 0.0
        why = (f"; {round(gap)} periods: {round(gap) - 1} row(s) missing before this line"
               if gap > 1.5 and abs(gap - round(gap)) < 1e-3 else "")
        raise LogError(f"{src}, line {row_lines[i]}, column t: t = {rows[i][idx[0]].strip()} s after "
                       f"{rows[i - 1][idx[0]].strip()} s{why}; the sampling must be uniform and increasing (period {L:.6g} s)")
    q, u = data[:, 1:1 + n], data[:, 1 + n:1 + 2 * n]
    P_L = data[:, 1 + 2 * n:] if nP else None
    return RunLog(t=t, q=q, u=u, P_L=P_L, source=src, lines=np.asarray(row_lines))


# plausibility at the host boundary: a log that no run of this arm can have (a unit slip, another
# arm's log, a wrong column) is refused naming the column and line, instead of being fitted
U_FACTOR = 2.0  # |u| beyond this times the valve's rated current u_max: not a current in mA
Q_MARGIN = 0.05  # [rad or m] beyond the joint's range
SPEED_FACTOR = 2.0  # joint speeds beyond this times the no-load speed (full valve opening)
SPEED_SPAN_S = 0.01  # [s] speeds are read over this span (the encoder noise averaged out)


def check_plausible(log: RunLog, model, L: float | None = None) -> None:
    """``LogError`` when ``log`` cannot come from a run of ``model`` sampled every ``L`` [s]:
    a current beyond ``U_FACTOR`` × the valve's rating u_max [mA], a position outside the joint's
    range [q_min, q_max] (± ``Q_MARGIN``; one that fits in degrees is said to), a speed beyond
    ``SPEED_FACTOR`` × the no-load speed, load pressures that are not in Pa (``_check_pressures``),
    or a sample period other than ``L`` (the controller's,
    which the replay runs at). Each message names the file, line and column."""
    from hydrojax.hydraulics import no_load_speed

    src, n = log.source, log.n
    if L is not None and abs(log.L - L) > 1e-6 * L:
        raise LogError(f"{src}, column t: sampled every {log.L * 1e3:.6g} ms, the config's controller.L is "
                       f"{L * 1e3:.6g} ms; set controller.L = {log.L:.9g} in the config, or give a log of this arm's "
                       "controller period")
    u_max = np.broadcast_to(np.asarray(model.hyd.u_max, float), (n,))
    over = np.abs(log.u) > U_FACTOR * u_max
    if over.any():
        k, j = np.argwhere(over)[0]
        raise LogError(f"{src}, line {log.line(k)}, column u_{j + 1}: {log.u[k, j]:g} mA is "
                       f"{abs(log.u[k, j]) / u_max[j]:.3g} times the valve's rated current ({u_max[j]:g} mA); "
                       "the currents must be in mA")
    lo, hi = (np.asarray(getattr(model.body, x), float) for x in ("q_min", "q_max"))
    out = (log.q < lo - Q_MARGIN) | (log.q > hi + Q_MARGIN)
    if out.any():
        k, j = np.argwhere(out)[0]
        x, unit = log.q[k, j], "m" if model.body.joint_types[j] == "P" else "rad"
        hint = ""
        if unit == "rad" and np.all((np.radians(log.q[:, j]) >= lo[j] - Q_MARGIN) & (np.radians(log.q[:, j]) <= hi[j] + Q_MARGIN)):
            hint = f"; it looks like degrees ({x:g} deg = {np.radians(x):.6g} rad): give the positions in rad"
        elif unit == "m" and np.all((log.q[:, j] * 1e-3 >= lo[j] - Q_MARGIN) & (log.q[:, j] * 1e-3 <= hi[j] + Q_MARGIN)):
            hint = "; it looks like mm: give the positions in m"
        raise LogError(f"{src}, line {log.line(k)}, column q_{j + 1}: {x:g} {unit} is outside joint {j + 1}'s range "
                       f"[{lo[j]:g}, {hi[j]:g}] {unit}{hint}")
    if log.P_L is not None:
        _check_pressures(log, model)
    m = max(1, int(round(SPEED_SPAN_S / log.L)))
    if log.q.shape[0] > m:
        v = (log.q[m:] - log.q[:-m]) / (m * log.L)
        v_max = SPEED_FACTOR * np.broadcast_to(np.asarray(no_load_speed(model.hyd), float), (n,))
        fast = np.abs(v) > v_max
        if fast.any():
            k, j = np.argwhere(fast)[0]
            unit = "m/s" if model.body.joint_types[j] == "P" else "rad/s"
            raise LogError(f"{src}, line {log.line(k + m)}, column q_{j + 1}: the joint moves at {abs(v[k, j]):.3g} {unit} "
                           f"over {m * log.L * 1e3:g} ms, {abs(v[k, j]) / v_max[j] * SPEED_FACTOR:.3g} times its no-load "
                           f"speed ({v_max[j] / SPEED_FACTOR:.3g} {unit}, the valve fully open): no run of this arm; "
                           "check the column's unit and the t column")


P_FACTOR = 1.5  # |P_L| beyond this times the highest pressure the circuit holds (P_s, P_relief): not Pa
P_FLOOR = 1e-3  # a log whose largest |P_L| is below this times P_s (0.2 bar at 210 bar): not Pa


def _check_pressures(log: RunLog, model) -> None:
    """``LogError`` when the P_L columns are not load pressures in Pa of ``model``'s actuators
    (``hydrojax.types.Hydraulics``: |P_L| stays below the supply pressure P_s, the relief valves
    crack at P_relief): a value beyond ``P_FACTOR`` × the larger of them, or a log whose largest
    pressure is below ``P_FLOOR`` × P_s (in bar, MPa or psi; or no sensor, written as zeros)."""
    src, n = log.source, log.n
    P_s = float(np.max(np.asarray(model.hyd.P_s, float)))
    top = np.maximum(P_s, np.broadcast_to(np.asarray(model.hyd.P_relief, float), (n,)))
    over = np.abs(log.P_L) > P_FACTOR * top
    if over.any():
        k, j = np.argwhere(over)[0]
        raise LogError(f"{src}, line {log.line(k)}, column P_L_{j + 1}: {log.P_L[k, j]:g} Pa is {abs(log.P_L[k, j]) / P_s:.3g} "
                       f"times the supply pressure ({P_s:g} Pa): no load pressure of this arm; the pressures must be in Pa")
    peak = float(np.max(np.abs(log.P_L)))
    if peak < P_FLOOR * P_s:
        k, j = np.unravel_index(int(np.argmax(np.abs(log.P_L))), log.P_L.shape)
        raise LogError(f"{src}, line {log.line(k)}, column P_L_{j + 1}: the largest load pressure of the log is {peak:g} Pa, "
                       f"{peak / P_s:.2g} of the supply pressure ({P_s:g} Pa = {P_s / 1e5:g} bar): it looks like bar, MPa or "
                       "psi; the pressures must be in Pa (leave the P_L columns out when they were not measured)")


def _last(header, j):
    return ", ".join(h for h in header if h.endswith(f"_{j}"))


def log_from_rollout(t, q0, P_L0, *, traj, noise=None, pressures: bool = True):
    """The log rows (t, q, u, P_L) of a rollout: row k holds the state at t_k (q0, P_L0 at k = 0,
    then ``traj`` shifted by one) and the current of period k. t: (K+1,) or (K,) [s] clock;
    noise: (K, n) encoder noise the controller saw (added to q), or None."""
    q = np.concatenate([np.asarray(q0)[None], np.asarray(traj.q)[:-1]])
    if noise is not None:
        q = q + np.asarray(noise)
    P = np.concatenate([np.asarray(P_L0)[None], np.asarray(traj.P_L)[:-1]]) if pressures else None
    K = q.shape[0]
    return np.asarray(t)[:K], q, np.asarray(traj.u), P
