"""Public rigid-body dynamics of hydrojax (paper eq. 6: M(q) q̈ + h(q, q̇) = τ).

Every function is pure JAX (jit, vmap, grad) and takes either a ``RigidBody`` or a full
``Model``; with a full Model the actuators' reflected rotor inertia N² J_m is the armature
(added to M's diagonal, to RNEA as armature·a and inside ABA), as in Pinocchio's ``armature``.
Payload: the body's point mass at the tool is part of the last link.
"""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax.rbda.aba import aba
from hydrojax.rbda.crba import crba
from hydrojax.rbda.kinematics import forward_kinematics, tool_jacobian, tool_pose, tool_position
from hydrojax.rbda.rnea import rnea

__all__ = [
    "forward_kinematics",
    "tool_pose",
    "tool_position",
    "tool_jacobian",
    "inverse_dynamics",
    "mass_matrix",
    "bias_forces",
    "gravity_forces",
    "forward_dynamics",
]


def inverse_dynamics(model, q, v, *, a):
    """q, v, a: (n,) → tau: (n,) [N m or N] = M(q) a + h(q, v) (RNEA; Pinocchio ``rnea``)."""
    return rnea(model, q, v, a=a)


def mass_matrix(model, q):
    """q: (n,) → M: (n, n) joint-space inertia (CRBA; Pinocchio ``crba``, symmetrised)."""
    return crba(model, q)


def bias_forces(model, q, v):
    """q, v: (n,) → h: (n,) [N m or N] Coriolis, centrifugal and gravity (Pinocchio ``nonLinearEffects``)."""
    return rnea(model, q, v, a=jnp.zeros_like(v))


def gravity_forces(model, q):
    """q: (n,) → g: (n,) [N m or N] gravity alone (Pinocchio ``computeGeneralizedGravity``)."""
    z = jnp.zeros_like(q)
    return rnea(model, q, z, a=z)


def forward_dynamics(model, q, v, *, tau):
    """q, v, tau: (n,) → a: (n,) [rad/s² or m/s²] (ABA; Pinocchio ``aba`` with armature)."""
    return aba(model, q, v, tau)
