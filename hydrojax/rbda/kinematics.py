"""Forward kinematics and the tool-frame Jacobian."""

from __future__ import annotations

import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda.common import as_body, joint_placements


def forward_kinematics(model, q):
    """World placement of every joint frame.

    q: (n,) [rad or m]. Returns R: (n, 3, 3) frame axes in world coordinates, p: (n, 3) [m] origins
    (Pinocchio's ``data.oMi[1:]``).
    """
    body = as_body(model)
    Rs, ps = joint_placements(body, q)
    R_w, p_w = jnp.eye(3, dtype=body.parent_R.dtype), jnp.zeros(3, dtype=body.parent_p.dtype)
    out_R, out_p = [], []
    for R, p in zip(Rs, ps):
        p_w = p_w + spatial.mv(R_w, p)
        R_w = spatial.mm(R_w, R)
        out_R.append(R_w)
        out_p.append(p_w)
    return jnp.stack(out_R), jnp.stack(out_p)


def tool_pose(model, q):
    """q: (n,) → (4, 4) homogeneous placement of the tool frame in the world [m]."""
    body = as_body(model)
    R, p = forward_kinematics(body, q)
    R_t = spatial.mm(R[-1], body.tool_R)
    p_t = p[-1] + spatial.mv(R[-1], body.tool_p)
    top = jnp.concatenate([R_t, p_t[:, None]], axis=1)
    bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype)
    return jnp.concatenate([top, bottom], axis=0)


def tool_position(model, q):
    """q: (n,) → (3,) [m] tool-frame origin in the world."""
    return tool_pose(model, q)[:3, 3]


def tool_jacobian(model, q):
    """q: (n,) → (6, n) tool Jacobian, rows [linear (m/s); angular (rad/s)] of the tool origin in
    world-aligned axes (Pinocchio ``LOCAL_WORLD_ALIGNED``), per unit joint velocity."""
    body = as_body(model)
    R, p = forward_kinematics(body, q)
    p_t = p[-1] + spatial.mv(R[-1], body.tool_p)
    cols = []
    for i, jt in enumerate(body.joint_types):
        z = spatial.mv(R[i], body.axis[i])
        if jt == "R":
            cols.append(jnp.concatenate([spatial.cross(z, p_t - p[i]), z]))
        else:
            cols.append(jnp.concatenate([z, jnp.zeros_like(z)]))
    return jnp.stack(cols, axis=1)
