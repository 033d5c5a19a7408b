"""Joint-space inertia matrix by the Composite Rigid Body Algorithm (Featherstone RBDA, Table 6.2)."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda.common import as_body, body_inertias, joint_placements, motion_subspace


def crba(model, q):
    """q: (n,) → M: (n, n) [kg m², kg m, kg] symmetric positive definite, armature on the diagonal."""
    body = as_body(model)
    n = body.n
    Rs, ps = joint_placements(body, q)
    Xs = [spatial.xform(Rs[i], ps[i]) for i in range(n)]
    Ss = [motion_subspace(body, i) for i in range(n)]
    Ic = body_inertias(body)
    # backward pass: composite inertias of the subtrees
    for i in reversed(range(1, n)):
        Ic[i - 1] = Ic[i - 1] + spatial.mm(Xs[i].T, spatial.mm(Ic[i], Xs[i]))
    M = [[None] * n for _ in range(n)]
    for i in range(n):
        F = spatial.mv(Ic[i], Ss[i])
        M[i][i] = jnp.sum(Ss[i] * F) + body.armature[i]
        for j in reversed(range(i)):  # walk to the root
            F = spatial.mtv(Xs[j + 1], F)
            M[i][j] = M[j][i] = jnp.sum(Ss[j] * F)
    return jnp.stack([jnp.stack(row) for row in M])
