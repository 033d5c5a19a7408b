"""Forward dynamics by the Articulated Body Algorithm (Featherstone RBDA, Table 7.1)."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda.common import as_body, body_inertias, gravity_accel, joint_placements, motion_subspace


def aba(model, q, v, tau):
    """Joint accelerations from joint forces, armature included.

    q, v, tau: (n,) [rad, rad/s, N m or m, m/s, N]. Returns a: (n,) [rad/s² or m/s²].
    """
    body = as_body(model)
    n = body.n
    Rs, ps = joint_placements(body, q)
    IA = body_inertias(body)
    Xs, Ss, cs, pA = [], [], [], []
    # pass 1 (forward): velocities, velocity-product accelerations, bias forces
    vel = jnp.zeros(6, dtype=body.axis.dtype)
    for i in range(n):
        X, S = spatial.xform(Rs[i], ps[i]), motion_subspace(body, i)
        vel = spatial.mv(X, vel) + S * v[i]
        cs.append(spatial.cross_motion(vel, S * v[i]))
        pA.append(spatial.cross_force(vel, spatial.mv(IA[i], vel)))
        Xs.append(X)
        Ss.append(S)
    # pass 2 (backward): articulated inertias
    U, D, u = [None] * n, [None] * n, [None] * n
    for i in reversed(range(n)):
        U[i] = spatial.mv(IA[i], Ss[i])
        D[i] = jnp.sum(Ss[i] * U[i]) + body.armature[i]
        u[i] = tau[i] - jnp.sum(Ss[i] * pA[i])
        if i > 0:
            Ia = IA[i] - U[i][:, None] * U[i][None, :] / D[i]
            pa = pA[i] + spatial.mv(Ia, cs[i]) + U[i] * (u[i] / D[i])
            IA[i - 1] = IA[i - 1] + spatial.mm(Xs[i].T, spatial.mm(Ia, Xs[i]))
            pA[i - 1] = pA[i - 1] + spatial.mtv(Xs[i], pa)
    # pass 3 (forward): accelerations
    acc = gravity_accel(body)
    qdd = []
    for i in range(n):
        a_i = spatial.mv(Xs[i], acc) + cs[i]
        qdd.append((u[i] - jnp.sum(U[i] * a_i)) / D[i])
        acc = a_i + Ss[i] * qdd[-1]
    return jnp.stack(qdd)
