"""What every algorithm needs: the rigid body of a model and the joint placements in the URDF's
(Pinocchio's) frames (the kinematics; the recursions run in ``rbda.aligned``'s frames)."""

from __future__ import annotations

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
