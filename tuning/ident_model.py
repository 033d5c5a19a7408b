"""The replay model of identification (``tuning.identify``, whose module doc states the method):
the unknowns (log-factors on Model leaves), the multiple-shooting windows cut from logs, each
window's start state with its start corrections, the open-loop replay of the logged currents
(``lax.scan`` over the control periods) and the whitened residuals of one window."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import integrators, plant
from hydrojax.dynamics import inverse_dynamics
from hydrojax.hydraulics import saturate_current
from hydrojax.types import Model, PlantOptions, PlantState
from tuning.plants import get_leaf, set_leaf

# name -> (Model paths scaled together, per joint?, PlantOptions flag that must be on or None)
PARAMS = {
    "beta_e": ((("hyd", "beta_e"),), True, None),
    "C_tm": ((("hyd", "C_tm"),), True, None),
    "Cd_w": ((("hyd", "Cd_w"),), True, None),
    "F_c": ((("nl", "F_c"), ("nl", "F_s")), True, "friction"),  # Coulomb level; breakaway F_s keeps its ratio
    "B_m": ((("hyd", "B_m"),), True, None),
    "dead_zone": ((("nl", "dead_zone"),), True, "dead_zone"),
    "hysteresis": ((("nl", "hysteresis"),), True, "hysteresis"),  # valve loop width (data-sheet hysteresis)
    "threshold": ((("nl", "threshold"),), True, "hysteresis"),  # current change that reverses the valve
    "payload": ((("body", "payload_mass"),), False, None),
}
DEFAULT_NAMES = tuple(PARAMS)


class Unknown(NamedTuple):
    """One scalar unknown: label ("beta_e[J3]"), parameter name, joint index (or None), nominal."""

    label: str
    name: str
    joint: int | None
    nominal: float


def _param_entry(name: str, model: Model):
    if name in PARAMS:
        return PARAMS[name]
    parts = tuple(name.split("."))
    try:
        leaf = get_leaf(model, parts)
    except AttributeError:
        leaf = None
    if len(parts) != 2 or leaf is None or not hasattr(leaf, "ndim"):
        raise ValueError(f"identify: unknown parameter {name!r} (known: {', '.join(PARAMS)}, or a Model leaf "
                         "like 'hyd.tau_v', 'nl.hysteresis')")
    return ((parts,), leaf.ndim == 1, None)


def unknowns(model: Model, names, opts: PlantOptions):
    """The scalar unknowns of ``names`` and the ones left out, with why: (list[Unknown], dict label->reason)."""
    out, skipped = [], {}
    jn = model.body.joint_names
    for name in names:
        paths, per_joint, flag = _param_entry(name, model)
        nominal = np.asarray(get_leaf(model, paths[0]), float)
        idx = range(model.n) if per_joint else [None]
        for j in idx:
            label = f"{name}[{jn[j]}]" if j is not None else name
            nom = float(nominal[j] if j is not None else nominal)
            if flag is not None and not getattr(opts, flag):
                skipped[label] = f"not in the plant model (plant option {flag} is off)"
            elif nom == 0:
                skipped[label] = "nominal value is 0: a factor cannot move it"
            else:
                out.append(Unknown(label, name, j, nom))
    return out, skipped


def apply(model: Model, unk, theta, *, bound: float | None = None) -> Model:
    """The model with every unknown scaled by exp(θ); θ: (p,) log-factors (clamped smoothly to
    ±bound first when bound is given)."""
    f = jnp.exp(theta if bound is None else bound * jnp.tanh(theta / bound))
    for name in dict.fromkeys(u.name for u in unk):
        paths, per_joint, _ = _param_entry(name, model)
        ii = [i for i, u in enumerate(unk) if u.name == name]
        for path in paths:
            leaf = get_leaf(model, path)
            if per_joint:
                js = jnp.asarray([unk[i].joint for i in ii])
                leaf = leaf * jnp.ones_like(leaf).at[js].set(f[jnp.asarray(ii)].astype(leaf.dtype))
            else:
                leaf = leaf * f[ii[0]].astype(leaf.dtype)
            model = set_leaf(model, path, leaf)
    return model


# ---------------------------------------------------------------- windows
class Windows(NamedTuple):
    """Multiple-shooting windows, batch axis first. q0, v0, a0: (B, n) start state and local fit;
    P0: (B, n) logged start pressure (NaN where not logged); u_prev: (B, n) [mA];
    u: (B, W, n) [mA]; q: (B, W, n) logged positions of the W rows after the start; P: (B, W, n)
    logged pressures (or zeros); t: (B, W) [s]; has_P: () bool."""

    q0: jax.Array
    v0: jax.Array
    a0: jax.Array
    P0: jax.Array
    u_prev: jax.Array
    u: jax.Array
    q: jax.Array
    P: jax.Array
    t: jax.Array


def local_fit(q, half: int, L: float):
    """Savitzky-Golay (local quadratic over 2·half+1 rows) velocity and acceleration of q (K, n)
    [rad or m] sampled every L [s]; rows near the ends use the window shifted inside.
    Returns v, a: (K, n)."""
    K = q.shape[0]
    half = max(1, min(half, (K - 1) // 2))
    x = np.arange(-half, half + 1) * L
    V = np.vander(x, 3, increasing=True)  # columns 1, x, x²
    P = np.linalg.pinv(V)  # rows: coefficients c0, c1, c2
    v, a = np.empty_like(q), np.empty_like(q)
    for k in range(K):  # host-side set-up, once per log
        c = min(max(k, half), K - 1 - half)
        seg = q[c - half:c + half + 1]
        coef = P @ seg
        dx = (k - c) * L
        v[k] = coef[1] + 2 * coef[2] * dx
        a[k] = 2 * coef[2]
    return v, a


def make_windows(logs, window: int, sg_half: int, *, max_windows: int = 0) -> Windows:
    """Cut logs (``RunLog``) into windows of ``window`` periods (the last partial one dropped);
    with ``max_windows`` > 0, at most that many of them, evenly spaced over the logs."""
    parts = []
    has_P = all(lg.P_L is not None for lg in logs)
    for lg in logs:
        K = lg.q.shape[0]
        v, a = local_fit(lg.q, sg_half, lg.L)
        nw = (K - 1) // window
        if nw == 0:
            raise ValueError(f"{lg.source}: {K} rows, too short for one identification window of {window} periods")
        for j in range(nw):
            s = j * window
            rows = slice(s + 1, s + window + 1)
            parts.append(dict(
                q0=lg.q[s], v0=v[s], a0=a[s],
                P0=lg.P_L[s] if has_P else np.full(lg.n, np.nan),
                u_prev=lg.u[max(s - 1, 0)], u=lg.u[s:s + window], q=lg.q[rows],
                P=lg.P_L[rows] if has_P else np.zeros_like(lg.q[rows]), t=lg.t[rows]))
    if 0 < max_windows < len(parts):
        parts = [parts[i] for i in np.unique(np.round(np.linspace(0, len(parts) - 1, max_windows)).astype(int))]
    stack = {k: jnp.asarray(np.stack([p[k] for p in parts])) for k in parts[0]}
    return Windows(**stack)


def start_state(model: Model, opts: PlantOptions, q0, v0, a0, P0, u_prev, has_P: bool, dq, dv, dP, dh):
    """The plant state at a window start (module doc) plus the window's start corrections
    dq (n,) [rad or m], dv (n,) [rad/s or m/s], dP (n,) [Pa] and dh (n,) [mA] (valve-play
    memory; no effect without the hysteresis option). Returns (PlantState, hys)."""
    if has_P:
        P_L = P0
    else:
        tau = inverse_dynamics(model, q0, v0, a=a0) + model.hyd.B_m * v0
        if opts.friction:
            tau = tau + plant.friction_torque(model, opts, v0)
        P_L = tau / (model.hyd.eta * model.hyd.N * model.hyd.D)
    hys = plant.valve_memory(opts, saturate_current(model.hyd, u_prev) + dh)
    x_cmd, _ = plant.valve_input(model, opts, u_prev, hys=hys)
    return PlantState(q=q0 + dq, v=v0 + dv, P_L=P_L + dP, x_v=x_cmd), hys


def replay(model: Model, opts: PlantOptions, L: float, *, state: PlantState, hys, u):
    """Open-loop replay of currents u (W, n) [mA] from ``state``: positions and pressures after
    each period, (W, n) each."""

    def period(c, u_k):
        s, h = c
        x_cmd, h = plant.valve_input(model, opts, u_k, hys=h)
        s = integrators.advance(model, opts, s, x_cmd=x_cmd, L=L)
        return (s, h), (s.q, s.P_L)

    return jax.lax.scan(period, (state, hys), u)[1]


# scales of the per-window start corrections (the optimiser works in preconditioned coordinates,
# these only keep the unknowns of order 1)
Q_SCALE = 1e-5  # [rad or m]
V_SCALE = 1e-3  # [rad/s or m/s]
P_SCALE = 1e5  # [Pa]
H_SCALE = 0.1  # [mA]


NC = 4  # start corrections per joint: q, v, P_L, valve-play memory


def corrections(d):
    """(4n,) scaled start corrections → dq, dv, dP, dh (n,) each, in SI units and mA."""
    dq, dv, dP, dh = jnp.split(d, NC)
    return Q_SCALE * dq, V_SCALE * dv, P_SCALE * dP, H_SCALE * dh


class Problem(NamedTuple):
    """What the residual needs besides the unknowns (static parts as Python objects)."""

    model: Model
    unk: list
    opts: PlantOptions
    L: float
    has_P: bool
    bound: float


def window_residual(pb: Problem, phi, d, *, w1, sig_q, sig_P):
    """Whitened residuals of one window: phi (p,) log-factors (no clamp), d (4n,) start
    corrections of q, v, P_L, play memory in units of Q_SCALE, V_SCALE, P_SCALE, H_SCALE; w1: one window of
    ``Windows``. Returns (W·n·c,)."""
    m = apply(pb.model, pb.unk, phi, bound=None)
    s, h = start_state(m, pb.opts, w1.q0, w1.v0, w1.a0, w1.P0, w1.u_prev, pb.has_P, *corrections(d))
    q, P = replay(m, pb.opts, pb.L, state=s, hys=h, u=w1.u)
    r = ((q - w1.q) / sig_q).reshape(-1)
    if pb.has_P:
        r = jnp.concatenate([r, ((P - w1.P) / sig_P).reshape(-1)])
    return r


def all_residuals(pb: Problem, phi, D, *, w: Windows, sig_q, sig_P):
    """(B·W·n·c,) residuals of all windows; D: (B, 4n) start corrections."""
    return jax.vmap(lambda d, w1: window_residual(pb, phi, d, w1=w1, sig_q=sig_q, sig_P=sig_P))(D, w).reshape(-1)

