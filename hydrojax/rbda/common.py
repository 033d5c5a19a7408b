"""What every algorithm needs: the rigid body of a model, joint transforms, motion subspaces,
and body inertias with the payload merged into the last body."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.types import Model, RigidBody


def as_body(model) -> RigidBody:
    """A ``RigidBody`` for the dynamics: a full ``Model`` contributes its actuators' reflected
    rotor inertia N² J_m as the armature (MODEL.md); a bare ``RigidBody`` keeps its own."""
    if isinstance(model, Model):
        return model.body.replace(armature=model.hyd.N**2 * model.hyd.J_m)
    if isinstance(model, RigidBody):
        return model
    raise TypeError(f"expected a hydrojax Model or RigidBody, got {type(model).__name__}")


def joint_placements(body: RigidBody, q):
    """Placement of body i in body i−1 for joint positions q: lists of R_i (3, 3), p_i (3,) [m]."""
    Rs, ps = [], []
    for i, jt in enumerate(body.joint_types):
        R0, p0, ax = body.parent_R[i], body.parent_p[i], body.axis[i]
        if jt == "R":
            Rs.append(spatial.mm(R0, spatial.axis_rotation(ax, q[i])))
            ps.append(p0)
        else:
            Rs.append(R0)
            ps.append(p0 + spatial.mv(R0, ax) * q[i])
    return Rs, ps


def motion_subspace(body: RigidBody, i):
    """(6,) joint motion subspace S_i in body frame i: [axis; 0] revolute, [0; axis] prismatic."""
    z = jnp.zeros_like(body.axis[i])
    return jnp.concatenate([body.axis[i], z] if body.joint_types[i] == "R" else [z, body.axis[i]])


def body_inertias(body: RigidBody):
    """(6, 6) spatial inertia of every body at its origin, the payload point mass in the last."""
    Is = [spatial.spatial_inertia(body.mass[i], body.com[i], body.inertia[i]) for i in range(body.n)]
    c = spatial.mv(body.tool_R, body.payload_p) + body.tool_p
    Is[-1] = Is[-1] + spatial.spatial_inertia(body.payload_mass, c, jnp.zeros_like(body.tool_R))
    return Is


def gravity_accel(body: RigidBody):
    """(6,) fictitious base acceleration [0; −g] that puts gravity into the recursions."""
    return jnp.concatenate([jnp.zeros_like(body.gravity), -body.gravity])
