"""The Pinocchio bridge: the reference engine that ``hydrojax.dynamics`` is checked against.

Builds a Pinocchio model from the same URDF (with hydrojax's payload and armature), evaluates
every dynamics quantity on both sides at seeded random states and reports the errors. Used by
``hydrojax validate``, by ``hydrojax bench`` (its Pinocchio baseline) and by the parity tests.
Pinocchio is imported lazily, inside the functions that need it: the simulator never imports it,
and importing this module does not need it installed.

Errors: for each quantity, the max over samples of max|x - y| (absolute, SI units) and of
max|x - y| / max(max|y|, tiny) (relative, per sample); the check passes at relative 1e-9.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import jax
import numpy as np

TOL = 1e-9  # relative error bound of the check
TINY = 1e-12  # floor of the relative-error scale, for quantities that are exactly zero
QUANTITIES = ("fk", "tool_pose", "tool_jacobian", "M", "h", "g", "rnea", "aba")
DESCRIPTIONS = {
    "fk": "joint placements oMi [R | p]",
    "tool_pose": "tool frame pose (4x4)",
    "tool_jacobian": "tool Jacobian, LOCAL_WORLD_ALIGNED",
    "M": "mass matrix (CRBA)",
    "h": "nonlinear effects h(q, v)",
    "g": "generalized gravity g(q)",
    "rnea": "inverse dynamics (RNEA)",
    "aba": "forward dynamics (ABA)",
}


# ------------------------------------------------------------------------------------------------
# Pinocchio side


def leaf_link(urdf_path) -> str:
    """Name of the last link of a serial-chain URDF (the link that is no joint's parent)."""
    root = ET.parse(str(urdf_path)).getroot()
    links = [l.get("name") for l in root.findall("link")]
    parents = {j.find("parent").get("link") for j in root.findall("joint")}
    leaves = [l for l in links if l not in parents]
    if len(leaves) != 1:
        raise ValueError(f"{urdf_path}: expected one leaf link in a serial chain, found {leaves}")
    return leaves[0]


def pinocchio_model(urdf_path, tool_link="tool", payload_mass=0.0, *, payload_p=(0.0, 0.0, 0.0), armature=None):
    """Pinocchio model of a fixed-base serial-chain URDF, with the payload and armature of hydrojax.

    urdf_path: URDF file. tool_link: link whose frame is the tool frame (None: the chain's leaf link).
    payload_mass: [kg] point mass at payload_p: (3,) [m] in the tool frame, added to the last
    joint's inertia as ``pin.Inertia(m, c, 0)`` with c = (tool placement in the last joint) * p.
    armature: (nv,) [kg m² or kg] reflected actuator inertia, or None (zeros).
    Returns (pin_model, tool_frame_id).
    """
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(urdf_path))
    if tool_link is None:
        tool_link = leaf_link(urdf_path)
    if not model.existFrame(tool_link):
        raise ValueError(f"{urdf_path}: no frame named {tool_link!r} in the Pinocchio model")
    fid = model.getFrameId(tool_link)
    frame = model.frames[fid]
    last = model.njoints - 1
    if frame.parentJoint != last:
        raise ValueError(f"{urdf_path}: tool link {tool_link!r} is not carried by the last joint")
    c = frame.placement.act(np.asarray(payload_p, dtype=float).reshape(3))
    model.inertias[last] = model.inertias[last] + pin.Inertia(float(payload_mass), c, np.zeros((3, 3)))
    if armature is not None:
        model.armature = np.asarray(armature, dtype=float).reshape(model.nv)
    return model, fid


def pin_configuration(pin_model, q) -> np.ndarray:
    """(nq,) Pinocchio configuration of joint positions q: (nv,); continuous joints are (cos, sin)."""
    q = np.asarray(q, dtype=float)
    q_pin = np.zeros(pin_model.nq)
    for j in range(1, pin_model.njoints):
        jm = pin_model.joints[j]
        qi = q[jm.idx_v]
        if jm.nq == 2:  # RevoluteUnbounded(Unaligned): unit complex number
            q_pin[jm.idx_q : jm.idx_q + 2] = (np.cos(qi), np.sin(qi))
        elif jm.nq == 1:
            q_pin[jm.idx_q] = qi
        else:
            raise ValueError(f"joint {pin_model.names[j]!r}: unsupported Pinocchio joint {jm.shortname()}")
    return q_pin


def reference(pin_model, tool_frame_id, q, *, v, a, tau) -> dict:
    """Pinocchio values of every quantity at one state, each computed with a fresh ``pin.Data``.

    q, v, a, tau: (n,). Returns numpy arrays: fk (n, 3, 4) [R | p] of data.oMi[1:], tool_pose (4, 4),
    tool_jacobian (6, n), M (n, n) full symmetric, h, g, rnea, aba (n,).
    """
    import pinocchio as pin

    m = pin_model
    qp = pin_configuration(m, q)
    v, a, tau = (np.asarray(x, dtype=float) for x in (v, a, tau))
    out = {}

    d = m.createData()
    pin.forwardKinematics(m, d, qp)
    out["fk"] = np.stack([np.hstack([d.oMi[i].rotation, d.oMi[i].translation[:, None]]) for i in range(1, m.njoints)])

    d = m.createData()
    pin.framesForwardKinematics(m, d, qp)
    out["tool_pose"] = np.array(d.oMf[tool_frame_id].homogeneous)

    d = m.createData()
    pin.computeJointJacobians(m, d, qp)
    pin.updateFramePlacements(m, d)
    out["tool_jacobian"] = np.array(pin.getFrameJacobian(m, d, tool_frame_id, pin.LOCAL_WORLD_ALIGNED))

    d = m.createData()
    M = np.array(pin.crba(m, d, qp))
    out["M"] = np.triu(M) + np.triu(M, 1).T  # Pinocchio guarantees the upper triangle only

    d = m.createData()
    out["h"] = np.array(pin.nonLinearEffects(m, d, qp, v))
    d = m.createData()
    out["g"] = np.array(pin.computeGeneralizedGravity(m, d, qp))
    d = m.createData()
    out["rnea"] = np.array(pin.rnea(m, d, qp, v, a))
    d = m.createData()
    out["aba"] = np.array(pin.aba(m, d, qp, v, tau))
    return out


# ------------------------------------------------------------------------------------------------
# hydrojax side


def armature_of(model) -> np.ndarray:
    """(n,) armature the dynamics use: N² J_m for a full Model, ``body.armature`` for a RigidBody."""
    from hydrojax.types import Model

    if isinstance(model, Model):
        return np.asarray(model.hyd.N, dtype=float) ** 2 * np.asarray(model.hyd.J_m, dtype=float)
    arm = model.armature
    return np.zeros(model.n) if arm is None else np.asarray(arm, dtype=float).reshape(model.n)


def _body(model):
    from hydrojax.types import Model

    return model.body if isinstance(model, Model) else model


def quantities(model, q, v, a, tau) -> dict:
    """hydrojax values of every quantity at one state (pure JAX; jit and vmap it outside)."""
    import jax.numpy as jnp

    from hydrojax import dynamics as dyn

    R, p = dyn.forward_kinematics(model, q)
    return {
        "fk": jnp.concatenate([R, p[:, :, None]], axis=-1),
        "tool_pose": dyn.tool_pose(model, q),
        "tool_jacobian": dyn.tool_jacobian(model, q),
        "M": dyn.mass_matrix(model, q),
        "h": dyn.bias_forces(model, q, v),
        "g": dyn.gravity_forces(model, q),
        "rnea": dyn.inverse_dynamics(model, q, v, a=a),
        "aba": dyn.forward_dynamics(model, q, v, tau=tau),
    }


def _batched_quantities(model, q, v, a, tau):
    return jax.vmap(quantities, in_axes=(None, 0, 0, 0, 0))(model, q, v, a, tau)


# (model, q, v, a, tau) with (B, n) states → ``quantities`` of each state, the model shared; one
# jit-compiled function, so repeated calls on the same model structure and batch size reuse it
batched_quantities = jax.jit(_batched_quantities)


def sample_states(body, n_samples: int, seed: int):
    """Seeded random states (q, v, a, tau), each (n_samples, n), q inside the joint limits.

    q is drawn in the inner 90 % of each joint's range (continuous or unlimited joints: [-π, π]),
    then nudged at least 0.02 rad (or 0.01 m) away from multiples of π/2 (or from 0 m), so no
    sample sits on a symmetric pose where errors could cancel.
    """
    rng = np.random.default_rng(seed)
    n = body.n
    lo = np.asarray(body.q_min, dtype=float).reshape(n) if body.q_min is not None else np.full(n, -np.pi)
    hi = np.asarray(body.q_max, dtype=float).reshape(n) if body.q_max is not None else np.full(n, np.pi)
    valid = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    lo = np.maximum(np.where(valid, lo, -np.pi), -10.0)
    hi = np.minimum(np.where(valid, hi, np.pi), 10.0)
    q = lo + (hi - lo) * rng.uniform(0.05, 0.95, size=(n_samples, n))
    revolute = np.array([t == "R" for t in body.joint_types])
    unit = np.where(revolute, np.pi / 2, 1.0)
    gap = np.where(revolute, 0.02, 0.01)
    k = np.round(q / unit)
    d = q - k * unit
    d = np.where(np.abs(d) < gap, np.where(d < 0, -gap, gap), d)
    q = np.clip(k * unit + d, lo, hi)
    v = rng.uniform(-1.0, 1.0, size=(n_samples, n))
    a = rng.normal(size=(n_samples, n))
    tau = rng.normal(size=(n_samples, n)) * 50.0
    return q, v, a, tau


def errors(x, y) -> tuple[float, float]:
    """(max abs, max rel) over samples of x, y: (n_samples, ...); rel = max|x-y| / max(max|y|, tiny)."""
    x = np.asarray(x, dtype=float).reshape(len(x), -1)
    y = np.asarray(y, dtype=float).reshape(len(y), -1)
    err = np.max(np.abs(x - y), axis=1)
    scale = np.maximum(np.max(np.abs(y), axis=1), TINY)
    return float(np.max(err)), float(np.max(err / scale))


def compare(model, urdf_path, n_samples: int = 20, seed: int = 0, tool_link=None) -> dict:
    """Errors of hydrojax against Pinocchio on seeded random states of ``model`` loaded from urdf_path.

    model: hydrojax RigidBody or Model (payload and armature are read from it and given to
    Pinocchio too). tool_link: the tool link (None: the chain's leaf link, the loader's default).
    Returns {quantity: {"max_abs": float, "max_rel": float}} for the QUANTITIES.
    Needs ``jax_enable_x64`` on (float64) to reach the 1e-9 bound.
    """
    import jax.numpy as jnp

    body = _body(model)
    pin_model, fid = pinocchio_model(
        urdf_path,
        tool_link=tool_link,
        payload_mass=0.0 if body.payload_mass is None else float(body.payload_mass),
        payload_p=(0.0, 0.0, 0.0) if body.payload_p is None else np.asarray(body.payload_p, dtype=float),
        armature=armature_of(model),
    )
    if pin_model.nv != body.n or tuple(pin_model.names[1:]) != tuple(body.joint_names):
        raise ValueError(
            f"{urdf_path}: joints differ: hydrojax {tuple(body.joint_names)}, "
            f"Pinocchio {tuple(pin_model.names[1:])}"
        )
    q, v, a, tau = sample_states(body, n_samples, seed)
    ours = batched_quantities(model, *(jnp.asarray(x, dtype=jnp.float64) for x in (q, v, a, tau)))
    refs = [reference(pin_model, fid, q[s], v=v[s], a=a[s], tau=tau[s]) for s in range(n_samples)]
    result = {}
    for name in QUANTITIES:
        y = np.stack([r[name] for r in refs])
        e_abs, e_rel = errors(ours[name], y)
        result[name] = {"max_abs": e_abs, "max_rel": e_rel}
    return result
