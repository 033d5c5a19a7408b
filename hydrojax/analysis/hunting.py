"""Limit cycles of the valve nonlinearities ("hunting") by harmonic balance.

The certificate (``hydrojax.analysis.stability``) linearises the loop with the valve's play (hysteresis)
and dead zone left out: their slope inside the band is zero, so they have no useful small-signal
model. They do make the loop hunt. An integrating loop (TDC's u(k) = u(k−1) + …, on a valve
whose flow integrates to position) with a play in the valve has its lightly damped low-frequency
pair (about 0.5–0.7 Hz with the default gains) driven into a cycle whose size grows with the
play's width: the play's phase lag at small amplitudes turns that pair unstable, and at large
amplitudes it is stable again.

The describing-function (harmonic-balance) prediction, one joint at a time: replace joint j's
valve map by its describing function N_j(a), the complex gain of the fundamental of the output
for an input b + a sin θ around the operating current b (``valve_describing_function``: the
rollout's own ``plant.valve_input`` on a sampled period, so play, dead zone and current limit
act as they do in the simulation); the other joints keep the linearised valve. A cycle at
amplitude a* and frequency ω exists where the loop with that complex gain has an eigenvalue
e^{jωL} on the unit circle: ``hunting`` scans a, takes the largest a where the loop's spectral
radius ρ(a) falls through 1 (a stable cycle: smaller cycles grow, larger ones shrink), and reads
ω and the joint's position amplitude off the critical eigenvalue and its eigenvector.

Checked against simulation (``tests/test_hunting.py``): the default gains at rest with one joint's
play on give the simulated cycle's frequency within 10 % and its amplitude within a factor 1.5
(the describing function neglects the harmonics; it overestimated by 1.14–1.3× on J1, J3, J4, J6).
Where the task moves a joint steadily its play stays on one branch and the cycle may not start;
where it can (a joint at rest, noise) the prediction is the cycle's size.

Known limits (measured against the certificate study, ``experiments.studies.certificate``): with the dead zone in series it came out
1.6–1.7× high in amplitude and about 30 % low in frequency on the moving circle; a joint the task
holds still (J5) gets a large cycle that only grows from a disturbance it never sees
(``grows_from_mA`` says so); where the linear loop itself is unstable at the point, the cycle found
is the one the current limit bounds.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import plant
from hydrojax.analysis import stability
from hydrojax.rollout import RolloutConfig
from hydrojax.types import Model

SAMPLES = 256  # per period of the describing function's sinusoid
AMPLITUDES = np.geomspace(1e-3, 20.0, 48)  # [mA] valve-current amplitudes scanned (the current limit is 10 mA)


def play_describing_function(ratio):
    """Closed-form describing function of the ideal play (backlash) of half-width r, unit slope,
    for an input a sin θ: N(a/r) = (1/π)[π/2 + asin(1 − 2r/a) + 2(1 − 2r/a)√((r/a)(1 − r/a))]
    − j (4r/(π a))(1 − r/a) for a > r (0 below: the output does not move). ``ratio`` = a/r."""
    x = 1.0 / np.asarray(ratio, dtype=float)  # r/a
    inside = x >= 1.0
    x = np.minimum(x, 1.0)
    re = (np.pi / 2 + np.arcsin(1 - 2 * x) + 2 * (1 - 2 * x) * np.sqrt(x * (1 - x))) / np.pi
    im = -4 * x * (1 - x) / np.pi
    return np.where(inside, 0.0, re + 1j * im)


@functools.partial(jax.jit, static_argnames=("opts",))
def valve_describing_function(model: Model, opts, bias, amplitudes):
    """(A, n) complex describing function of each joint's valve map (``plant.valve_input``: current
    limit, play, dead zone, as ``opts`` switch them) for inputs bias + a sin θ, a in ``amplitudes``
    (A,) [mA], bias (n,) [mA]: the output's fundamental over its third period (the play's memory
    settles in the first) divided by a, relative to the linear valve (slope 1, N = 1)."""
    theta = 2 * jnp.pi * jnp.arange(3 * SAMPLES) / SAMPLES
    s, c = jnp.sin(theta), jnp.cos(theta)

    def one(a):
        u = bias[None, :] + a * s[:, None]  # (3M, n)

        def step(hys, uk):
            x_cmd, hys = plant.valve_input(model, opts, uk, hys=hys)
            return hys, x_cmd / model.hyd.K_v

        _, y = jax.lax.scan(step, plant.valve_memory(opts, bias), u)
        y, ss, cc = y[-SAMPLES:], s[-SAMPLES:, None], c[-SAMPLES:, None]
        b1, a1 = 2 * jnp.mean(y * ss, 0), 2 * jnp.mean(y * cc, 0)
        return (b1 + 1j * a1) / a

    return jax.vmap(one)(amplitudes)


def _loop_parts(Jc, Jp, n):
    """The real one-period map A (m, m) of the linearised loop (valve slope 1) from the blocks of
    ``stability._blocks``, and per joint j the rank-one part B_j C_j (n, m, m) that the valve's
    slope at joint j multiplies: with a complex gain N_j there, A(N) = A + (N_j − 1) B_j C_j."""
    mp, m = Jp.shape[0], Jc.shape[1]
    A = np.zeros((m, m))
    A[:mp, :] = Jp[:, mp:] @ Jc[:n]
    A[:mp, :mp] += Jp[:, :mp]
    A[mp:, :] = Jc[n:]
    BC = np.zeros((n, m, m))
    BC[:, :mp, :] = np.einsum("pj,jk->jpk", Jp[:, mp:], Jc[:n])
    return A, BC


def _radii(A, BCj, N):
    """(len(N),) largest |λ| with Im λ > 0 (an oscillation) of A + (N − 1) B_j C_j for each N."""
    lam = np.linalg.eigvals(A[None] + (np.asarray(N, complex) - 1.0)[:, None, None] * BCj[None])
    return np.max(np.where(lam.imag > 1e-12, np.abs(lam), 0.0), axis=1)


def _cycle(A, BCj, Jc, j, df, amplitudes, bisections: int = 12):
    """The stable cycle of joint j: None, or (a* [mA], frequency [rad per period], |q_j| / |u_j|
    of the critical mode, a_start [mA]: the smallest scanned amplitude with ρ ≥ 1, from which a
    cycle grows). ``df``: a (array) → the joint valve's describing function there. The amplitudes
    are scanned, the last fall of ρ through 1 bisected in log a."""
    rho = _radii(A, BCj, df(amplitudes))
    above = np.flatnonzero(rho >= 1.0)
    if above.size == 0 or above[-1] == len(rho) - 1:
        return None  # no cycle, or the loop is unstable at every amplitude scanned (the certificate's case)
    lo, hi = np.log(amplitudes[above[-1]]), np.log(amplitudes[above[-1] + 1])
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _radii(A, BCj, df(np.exp([mid])))[0] >= 1.0 else (lo, mid)
    a = float(np.exp(hi))
    lam, V = np.linalg.eig(A + (df(np.array([a]))[0] - 1.0) * BCj)
    up = np.flatnonzero(lam.imag > 1e-12)
    k = up[np.argmax(np.abs(lam[up]))]
    v = V[:, k]
    return a, float(abs(np.angle(lam[k]))), float(abs(v[j]) / max(abs(Jc[j] @ v), 1e-300)), float(amplitudes[above[0]])


def hunting(model: Model, gains, cfg: RolloutConfig, ops, joint_names=None, amplitudes=AMPLITUDES) -> dict:
    """The valve limit cycle of each joint predicted by harmonic balance (module doc), the worst
    over the operating points ``ops`` (a batch, leading axis P; ``stability.operating_points``).

    The valve map is that of ``cfg.plant`` with its play (hysteresis) and dead zone as the
    config switches them; without either the valve is linear and no joint hunts. Host-side.

    Returns {joint name: None, or {"frequency_hz", "current_mA" (amplitude a* of the valve current),
    "amplitude" [rad or m] and "amplitude_counts" of the joint's position, "t_s" (the point),
    "grows_from_mA" (the smallest current amplitude from which a cycle grows)}}, the largest
    amplitude over the points."""
    opts = cfg.plant
    n = int(np.asarray(ops.q_d).shape[-1])
    names = list(joint_names) if joint_names is not None else [f"J{j + 1}" for j in range(n)]
    out = {name: None for name in names}
    if not (opts.hysteresis or opts.dead_zone):
        return out
    Jc, Jp = (np.asarray(x) for x in stability._blocks_jit(model, gains, cfg, ops))
    res = np.asarray(model.nl.encoder_res)
    grid = np.asarray(amplitudes, dtype=float)
    log_a = np.log(grid)
    amps = jnp.asarray(grid)
    for p in range(Jc.shape[0]):
        op = jax.tree.map(lambda x: x[p], ops)
        # around the current the controller outputs there: the one that opens the valve to x_v
        N = np.asarray(valve_describing_function(model, opts, plant.valve_current(model, opts, op.plant.x_v), amps))
        A, BC = _loop_parts(Jc[p], Jp[p], n)
        for j in range(n):
            # between the grid's amplitudes the describing function is interpolated in log a
            df = (lambda a, Nj=N[:, j]: np.interp(np.log(a), log_a, Nj.real) + 1j * np.interp(np.log(a), log_a, Nj.imag))
            cyc = _cycle(A, BC[j], Jc[p], j, df, grid)
            if cyc is None:
                continue
            a, w, q_per_u, start = cyc
            q_amp = q_per_u * a
            if out[names[j]] is None or q_amp > out[names[j]]["amplitude"]:
                out[names[j]] = {"frequency_hz": w / (2 * np.pi * cfg.L), "current_mA": a, "amplitude": q_amp,
                                 "amplitude_counts": q_amp / float(res[j]), "t_s": float(np.asarray(op.k)) * cfg.L,
                                 "grows_from_mA": start}
    return out


__all__ = ["play_describing_function", "valve_describing_function", "hunting"]


def task_hunting(model, gains, cfg, *, q_d, n_points: int) -> dict:
    """``hunting`` of a gain set along the joint references q_d (K+1, n) with the valve's play and
    dead zone on (the arm's ``nl.hysteresis``, ``nl.threshold``, ``nl.dead_zone``), whatever
    ``cfg.plant`` says: the cycles a real valve would hunt in, at ``n_points`` operating points.
    Returns {"valve": the widths [mA], "points": n_points, "joints": per joint the cycle or None}."""
    import dataclasses

    import numpy as np

    from hydrojax.analysis.operating import operating_points

    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, hysteresis=True, dead_zone=True))
    ops = operating_points(model, q_d, cfg, n_points=n_points)
    nl = model.nl
    return {"valve": {"hysteresis_mA": np.asarray(nl.hysteresis).tolist(), "threshold_mA": np.asarray(nl.threshold).tolist(),
                      "dead_zone_mA": np.asarray(nl.dead_zone).tolist()},
            "points": n_points, "joints": hunting(model, gains, cfg, ops, model.body.joint_names)}
