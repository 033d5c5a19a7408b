"""Forward dynamics by the Articulated Body Algorithm (Featherstone RBDA, Table 7.1), in the
joint-aligned frames of ``rbda.aligned``: S is a unit column (U = IA S and Sᵀ x are element
picks), transforms are (E, r), and articulated inertias move to the parent by the block formula."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda import aligned as al


def aba(model, q, v, tau):
    """Joint accelerations from joint forces, armature included.

    q, v, tau: (n,) [rad, rad/s, N m or m, m/s, N]. Returns a: (n,) [rad/s² or m/s²].
    """
    return aba_aligned(al.chain(model), q, v, tau=tau)


def aba_aligned(ch: al.Chain, q, v, *, tau):
    """``aba`` on the constants of ``aligned.chain`` (the part of the work that runs per call
    inside a loop; the constants are loop-invariant)."""
    n = len(ch.kinds)
    X = [al.joint_transform(ch, i, q[i]) for i in range(n)]
    k = [al.subspace_index(t) for t in ch.kinds]
    S = [al.unit(ch, i) for i in range(n)]
    # pass 1 (forward): velocities, velocity-product accelerations, bias forces
    cs, pA = [None] * n, [None] * n
    for i in range(n):
        if i == 0:
            vel = S[0] * v[0]  # the base does not move: c_0 = 0
        else:
            vel = al.motion(*X[i], vel) + S[i] * v[i]
            cs[i] = spatial.cross_motion(vel, S[i] * v[i])
        pA[i] = spatial.cross_force(vel, spatial.mv(ch.Is[i], vel))
    # pass 2 (backward): articulated inertias
    IA = list(ch.Is)
    U, D, u = [None] * n, [None] * n, [None] * n
    for i in reversed(range(n)):
        U[i] = IA[i][:, k[i]]
        D[i] = U[i][k[i]] + ch.armature[i]
        u[i] = tau[i] - pA[i][k[i]]
        if i > 0:
            Ia = IA[i] - U[i][:, None] * U[i][None, :] / D[i]
            pa = pA[i] + spatial.mv(Ia, cs[i]) + U[i] * (u[i] / D[i])
            IA[i - 1] = IA[i - 1] + al.inertia_t(*X[i], Ia)
            pA[i - 1] = pA[i - 1] + al.force_t(*X[i], pa)
    # pass 3 (forward): accelerations
    acc = ch.a_grav
    qdd = []
    for i in range(n):
        acc = al.motion(*X[i], acc)
        if i > 0:
            acc = acc + cs[i]
        qdd.append((u[i] - jnp.sum(U[i] * acc)) / D[i])
        acc = acc + S[i] * qdd[-1]
    return jnp.stack(qdd)
