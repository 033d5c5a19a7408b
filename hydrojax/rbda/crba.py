"""Joint-space inertia matrix by the Composite Rigid Body Algorithm (Featherstone RBDA, Table 6.2),
in the joint-aligned frames of ``rbda.aligned``."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax.rbda import aligned as al


def crba(model, q):
    """q: (n,) → M: (n, n) [kg m², kg m, kg] symmetric positive definite, armature on the diagonal."""
    ch = al.chain(model)
    n = len(ch.kinds)
    X = [al.joint_transform(ch, i, q[i]) for i in range(n)]
    k = [al.subspace_index(t) for t in ch.kinds]
    Ic = list(ch.Is)
    # backward pass: composite inertias of the subtrees
    for i in reversed(range(1, n)):
        Ic[i - 1] = Ic[i - 1] + al.inertia_t(*X[i], Ic[i])
    M = [[None] * n for _ in range(n)]
    for i in range(n):
        F = Ic[i][:, k[i]]  # Ic S: a column pick
        M[i][i] = F[k[i]] + ch.armature[i]
        for j in reversed(range(i)):  # walk to the root
            F = al.force_t(*X[j + 1], F)
            M[i][j] = M[j][i] = F[k[j]]
    return jnp.stack([jnp.stack(row) for row in M])
