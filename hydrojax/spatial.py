"""Spatial algebra (Featherstone, "Rigid Body Dynamics Algorithms", ch. 2), 6-vectors [ω; v].

Small products are written as broadcast-multiply-sum instead of ``@``: on CPU each tiny ``@``
becomes its own library-matmul kernel, while multiply-sum fuses with its neighbours (faster on
the whole step).
"""

from __future__ import annotations

import jax.numpy as jnp


def mv(A, x):
    """(..., i, j) × (..., j) → (..., i)."""
    return jnp.sum(A * x[..., None, :], axis=-1)


def mtv(A, x):
    """Aᵀ x: (..., j, i) × (..., j) → (..., i)."""
    return jnp.sum(A * x[..., :, None], axis=-2)


def mm(A, B):
    """(..., i, k) × (..., k, j) → (..., i, j)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def cross(a, b):
    """(3, ...) × (3, ...) → (3, ...): the cross product along the first axis (trailing axes
    broadcast), without the library call (fuses)."""
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def skew(a):
    """(3,) → (3, 3) with skew(a) b = a × b."""
    z = jnp.zeros_like(a[0])
    return jnp.stack(
        [jnp.stack([z, -a[2], a[1]]), jnp.stack([a[2], z, -a[0]]), jnp.stack([-a[1], a[0], z])]
    )


def axis_rotation(axis, angle):
    """Rodrigues: (3,) unit axis, () angle [rad] → (3, 3) rotation."""
    K = skew(axis)
    return jnp.eye(3, dtype=K.dtype) + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * mm(K, K)


def xform(R, p):
    """Child placement in parent (R: child axes in parent coordinates, p: child origin [m]) →
    (6, 6) Plücker motion transform parent → child, X = [[E, 0], [−E p×, E]] with E = Rᵀ."""
    E = R.T
    # −E p× without a 3×3 product: row i of E p× is E_i × p, so −E p× has rows p × E_i
    # (``cross`` broadcasts over the columns of Eᵀ)
    return jnp.block([[E, jnp.zeros_like(E)], [cross(p, E.T).T, E]])


def cross_motion(v, m):
    """v × m for (6,) motion vectors [ω; v] (Featherstone's crm(v) m), without the 6×6 matrix:
    [ω × m_ω; ω × m_v + v × m_ω]. Cross products of slices fuse with their neighbours, where
    building crm(v) and multiplying costs a kernel more per use (5 % on the rollout)."""
    return jnp.concatenate([cross(v[:3], m[:3]), cross(v[:3], m[3:]) + cross(v[3:], m[:3])])


def cross_force(v, f):
    """v ×* f for a (6,) motion v and force f [n; f] (crf(v) f = −crm(v)ᵀ f): [ω × n + v × f; ω × f]."""
    return jnp.concatenate([cross(v[:3], f[:3]) + cross(v[3:], f[3:]), cross(v[:3], f[3:])])
