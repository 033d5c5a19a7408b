"""The closed loop a user would write without hydrojax: Python over the periods, ``pin.aba`` plus
numpy hydraulics (eq. 1 with hydrojax's smoothing, eq. 3, eq. 5, semi-implicit Euler, TDC eq. 7
with its one-sample delay and saturation): the baseline of ``hydrojax bench``."""

from __future__ import annotations

import time


def pinocchio_loop(model, gains, q_d, *, rcfg, K: int):
    """The closed loop a user would write without hydrojax: Python over K periods, ``pin.aba``.

    model, gains: hydrojax pytrees (read as float64 numpy); q_d: (≥K+1, n) joint references.
    Same plant (nominal options: nonlinear valve flow, no spool lag / dead zone / hysteresis /
    friction), same start at rest with holding pressures, same TDC law with the one-sample delay
    and the clipped u stored, same semi-implicit Euler with ``rcfg.plant.substeps`` steps.
    Returns (q: (K, n) after each period, seconds of the loop).
    """
    import numpy as np
    import pinocchio as pin

    from hydrojax.reference.pinocchio import pinocchio_model
    from hydrojax.arm import DEFAULT_URDF
    from hydrojax.hydraulics import P_EPS_REL, X_EPS_REL

    opts = rcfg.plant
    if (opts.flow, opts.spool_lag, opts.dead_zone, opts.hysteresis, opts.friction, opts.integrator) != (
            "nonlinear", False, False, False, False, "semi_implicit_euler") or rcfg.controller != "tdc":
        raise ValueError(f"the Pinocchio baseline covers the nominal plant with TDC only, got {rcfg}")
    f = lambda x: np.asarray(x, dtype=np.float64)
    h, b = model.hyd, model.body
    P_s, rho, Cd_w, K_v, u_max = f(h.P_s), f(h.rho), f(h.Cd_w), f(h.K_v), f(h.u_max)
    DN, etaND, B_m, C_tm = f(h.D) * f(h.N), f(h.eta) * f(h.N) * f(h.D), f(h.B_m), f(h.C_tm)
    gain = 4.0 * f(h.beta_e) / f(h.V_t)
    x_eps, p_eps = X_EPS_REL * K_v * u_max, P_EPS_REL * P_s  # the smoothing of hydraulics.valve_flow
    sq_rho = np.sqrt(rho)
    pm, _ = pinocchio_model(DEFAULT_URDF, tool_link="tool", payload_mass=float(b.payload_mass),
                            payload_p=f(b.payload_p), armature=f(h.N) ** 2 * f(h.J_m))
    pm.gravity.linear = f(b.gravity)
    data = pm.createData()
    if pm.nq != pm.nv:
        raise ValueError("the Pinocchio baseline assumes 1-DOF joints with nq == nv")

    K_c0 = np.maximum(f(h.K_c) - C_tm, 0.0)  # the valve's null leakage (hydraulics.null_leakage)
    x_c = np.maximum(2.0 * K_c0 * np.sqrt(rho * P_s) / Cd_w, 1e-12)

    def flow(x_v, P_L):  # eq. 1, smoothed as hydrojax.hydraulics.valve_flow, less the null leakage
        dP = P_s - np.tanh(x_v / x_eps) * P_L
        return Cd_w * x_v * dP / (dP * dP + p_eps * p_eps) ** 0.25 / sq_rho - K_c0 * P_L / (1.0 + (x_v / x_c) ** 2)

    # start at rest at q_d[0], holding pressures (hydraulics.holding_state: closed form + 6 Newton)
    q = f(q_d[0]).copy()
    v = np.zeros_like(q)
    P_L = pin.computeGeneralizedGravity(pm, data, q) / etaND
    leak = C_tm * P_L
    x_v = np.maximum(f(h.K_c), C_tm) * P_L * sq_rho / (Cd_w * np.sqrt(np.maximum(P_s - np.abs(P_L), p_eps)))
    dg_min = 0.1 * Cd_w * np.sqrt(p_eps / rho)
    for _ in range(6):
        th = np.tanh(x_v / x_eps)
        dP = P_s - th * P_L
        s = dP * dP + p_eps * p_eps
        root = dP / s**0.25
        droot = (0.5 * dP * dP + p_eps * p_eps) / s**1.25
        g = 1.0 / (1.0 + (x_v / x_c) ** 2)
        dQ = (Cd_w / sq_rho * (root + x_v * droot * (-P_L * (1.0 - th * th) / x_eps))
              + 2.0 * K_c0 * P_L * x_v * g * g / x_c**2)
        x_v = x_v - (flow(x_v, P_L) - leak) / np.maximum(dQ, dg_min)
    u_prev = x_v / K_v
    e1 = e2 = e3 = np.zeros_like(q)
    m_bar, zeta, w_n = f(gains.m_bar), f(gains.zeta), f(gains.omega_n)
    L = float(rcfg.L)
    c2, c1, c0 = m_bar / L**2, m_bar * 2.0 * zeta * w_n / L, m_bar * w_n**2
    dt, n_sub = L / opts.substeps, opts.substeps
    qd = f(q_d)
    out = np.empty((K, q.size))
    aba = pin.aba
    t0 = time.perf_counter()
    for k in range(K):
        e = qd[k] - q
        u = np.clip(u_prev + c2 * (e1 - 2.0 * e2 + e3) + c1 * (e1 - e2) + c0 * e1, -u_max, u_max)  # eq. 7
        u_prev, e3, e2, e1 = u, e2, e1, e
        x_cmd = K_v * np.clip(u, -u_max, u_max)  # valve stage: saturation
        for _ in range(n_sub):  # semi-implicit Euler
            a = aba(pm, data, q, v, etaND * P_L - B_m * v)
            v = v + dt * a
            P_L = P_L + dt * gain * (flow(x_cmd, P_L) - DN * v - C_tm * P_L)  # eq. 3
            q = q + dt * v
        out[k] = q
    return out, time.perf_counter() - t0
