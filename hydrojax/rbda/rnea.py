"""Inverse dynamics by the Recursive Newton-Euler Algorithm (Featherstone RBDA, Table 5.1), in the
joint-aligned frames of ``rbda.aligned``."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda import aligned as al


def rnea(model, q, v, *, a, gravity=True):
    """Joint forces that produce accelerations a at state (q, v), armature included.

    q, v, a: (n,) [rad, rad/s, rad/s² or m, m/s, m/s²]. Returns tau: (n,) [N m or N].
    ``gravity=False`` drops the gravity term (used by the bias split).
    """
    ch = al.chain(model)
    n = len(ch.kinds)
    X = [al.joint_transform(ch, i, q[i]) for i in range(n)]
    vel = jnp.zeros(6, dtype=ch.a_grav.dtype)
    acc = ch.a_grav if gravity else vel
    fs = []
    # forward pass: body velocities, accelerations and net forces
    for i in range(n):
        S = al.unit(ch, i)
        vel = al.motion(*X[i], vel) + S * v[i]
        acc = al.motion(*X[i], acc) + S * a[i] + spatial.cross_motion(vel, S * v[i])
        fs.append(spatial.mv(ch.Is[i], acc) + spatial.cross_force(vel, spatial.mv(ch.Is[i], vel)))
    # backward pass: project on the joint axes (an element pick) and pass the forces to the parents
    tau = [None] * n
    for i in reversed(range(n)):
        tau[i] = fs[i][al.subspace_index(ch.kinds[i])] + ch.armature[i] * a[i]
        if i > 0:
            fs[i - 1] = fs[i - 1] + al.force_t(*X[i], fs[i])
    return jnp.stack(tau)
