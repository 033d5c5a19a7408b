"""Inverse dynamics by the Recursive Newton-Euler Algorithm (Featherstone RBDA, Table 5.1)."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda.common import as_body, body_inertias, gravity_accel, joint_placements, motion_subspace


def rnea(model, q, v, a, gravity=True):
    """Joint forces that produce accelerations a at state (q, v), armature included.

    q, v, a: (n,) [rad, rad/s, rad/s² or m, m/s, m/s²]. Returns tau: (n,) [N m or N].
    ``gravity=False`` drops the gravity term (used by the bias split).
    """
    body = as_body(model)
    Rs, ps = joint_placements(body, q)
    Is = body_inertias(body)
    vel = jnp.zeros(6, dtype=body.axis.dtype)
    acc = gravity_accel(body) if gravity else vel
    Xs, Ss, fs = [], [], []
    # forward pass: body velocities, accelerations and net forces
    for i in range(body.n):
        X, S = spatial.xform(Rs[i], ps[i]), motion_subspace(body, i)
        vel = spatial.mv(X, vel) + S * v[i]
        acc = spatial.mv(X, acc) + S * a[i] + spatial.cross_motion(vel, S * v[i])
        Iv = spatial.mv(Is[i], vel)
        fs.append(spatial.mv(Is[i], acc) + spatial.cross_force(vel, Iv))
        Xs.append(X)
        Ss.append(S)
    # backward pass: project on the joint axes and pass the forces to the parents
    tau = [None] * body.n
    for i in reversed(range(body.n)):
        tau[i] = jnp.sum(Ss[i] * fs[i]) + body.armature[i] * a[i]
        if i > 0:
            fs[i - 1] = fs[i - 1] + spatial.mtv(Xs[i], fs[i])
    return jnp.stack(tau)
