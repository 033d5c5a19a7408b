"""URDF → ``RigidBody``: a stdlib-XML loader for serial chains (host side, numpy; outside jit).

Supported: one chain of revolute, continuous, prismatic and fixed joints, any axis, any joint
origin (xyz, rpy), any inertial origin. Fixed joints are merged into the parent link the way
Pinocchio's URDF parser does, so body i's frame is Pinocchio's joint frame i and body i's inertia
equals ``pin_model.inertias[i + 1]``. Anything else (a branching tree, floating or planar joints,
a negative mass, an inertia that is not positive definite, a joint naming an unknown link) is
refused with a ``URDFError`` that names the element.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import jax.numpy as jnp
import numpy as np

from hydrojax.types import RigidBody

_MOVABLE = {"revolute": "R", "continuous": "R", "prismatic": "P"}
_UNSUPPORTED = {"floating", "planar"}


class URDFError(ValueError):
    """A URDF that hydrojax cannot or must not load; the message names the element."""


def rpy_to_matrix(rpy) -> np.ndarray:
    """(3,) roll-pitch-yaw [rad] → (3, 3) rotation R = Rz(yaw) Ry(pitch) Rx(roll) (URDF convention)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _floats(text, n, where):
    try:
        vals = [float(x) for x in (text or "").split()]
    except ValueError:
        raise URDFError(f"{where}: expected {n} numbers, got {text!r}") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise URDFError(f"{where}: expected {n} finite numbers, got {text!r}")
    return np.array(vals)


def _origin(elem, where):
    """<origin xyz rpy> child of ``elem`` → (R (3,3), p (3,)); identity when absent."""
    o = elem.find("origin")
    if o is None:
        return np.eye(3), np.zeros(3)
    xyz = _floats(o.get("xyz", "0 0 0"), 3, f"{where} <origin xyz>")
    rpy = _floats(o.get("rpy", "0 0 0"), 3, f"{where} <origin rpy>")
    return rpy_to_matrix(rpy), xyz


def _inertial(link):
    """<inertial> of a link → (mass, com (3,), I_com (3,3)) in the link frame; massless if absent."""
    name = link.get("name")
    inert = link.find("inertial")
    if inert is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    where = f"link {name!r} <inertial>"
    m_el = inert.find("mass")
    if m_el is None:
        raise URDFError(f"{where}: missing <mass>")
    try:
        mass = float(m_el.get("value"))
    except (TypeError, ValueError):
        raise URDFError(f"{where}: <mass value> must be a number, got {m_el.get('value')!r}") from None
    if not np.isfinite(mass) or mass < 0:
        raise URDFError(f"{where}: mass must be finite and >= 0, got {mass}")
    R, com = _origin(inert, where)
    i_el = inert.find("inertia")
    if i_el is None:
        if mass > 0:
            raise URDFError(f"{where}: mass {mass} kg but no <inertia>")
        return 0.0, com, np.zeros((3, 3))
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    try:
        ixx, ixy, ixz, iyy, iyz, izz = (float(i_el.get(k, "0")) for k in keys)
    except ValueError:
        raise URDFError(f"{where}: <inertia> attributes must be numbers") from None
    I = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    if not np.all(np.isfinite(I)):
        raise URDFError(f"{where}: <inertia> has non-finite entries")
    if mass > 0:
        eig = np.linalg.eigvalsh(I)
        if eig[0] <= 0:
            raise URDFError(f"{where}: inertia is not positive definite (eigenvalues {eig})")
        a, b, c = eig
        tol = 1e-9 * eig[-1]
        if a + b < c - tol:
            raise URDFError(f"{where}: inertia violates the triangle inequality (principal moments {eig})")
    elif np.any(I != 0):
        raise URDFError(f"{where}: zero mass with a non-zero inertia")
    return mass, com, R @ I @ R.T


def _combine(m1, c1, I1, m2, c2, I2):
    """Two rigid inertias (mass, com, inertia about com) in one frame → their sum."""
    m = m1 + m2
    if m == 0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    c = (m1 * c1 + m2 * c2) / m

    def shift(mi, ci):
        d = ci - c
        return mi * (d @ d * np.eye(3) - np.outer(d, d))

    return m, c, I1 + shift(m1, c1) + I2 + shift(m2, c2)


def _chain(root_el, path):
    """Parse links and joints and order them as a single chain from the root link."""
    links = {}
    for link in root_el.findall("link"):
        name = link.get("name")
        if not name:
            raise URDFError(f"{path}: a <link> has no name")
        if name in links:
            raise URDFError(f"{path}: link {name!r} defined twice")
        links[name] = link
    joints_by_parent = {}
    children = set()
    for joint in root_el.findall("joint"):
        name, jtype = joint.get("name"), joint.get("type")
        if jtype in _UNSUPPORTED:
            raise URDFError(f"joint {name!r}: type {jtype!r} is not supported (serial chains of 1-DOF joints only)")
        if jtype not in _MOVABLE and jtype != "fixed":
            raise URDFError(f"joint {name!r}: unknown joint type {jtype!r}")
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            raise URDFError(f"joint {name!r}: needs <parent link> and <child link>")
        p, c = parent.get("link"), child.get("link")
        for role, lk in (("parent", p), ("child", c)):
            if lk not in links:
                raise URDFError(f"joint {name!r}: {role} link {lk!r} is not defined")
        if c in children:
            raise URDFError(f"link {c!r} is the child of more than one joint")
        children.add(c)
        if p in joints_by_parent:
            other = joints_by_parent[p].get("name")
            raise URDFError(
                f"link {p!r} has two child joints ({other!r} and {name!r}): branching trees are not supported"
            )
        joints_by_parent[p] = joint
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise URDFError(f"{path}: expected exactly one root link, found {roots}")
    order, link = [], roots[0]
    while link in joints_by_parent:
        joint = joints_by_parent[link]
        order.append(joint)
        link = joint.find("child").get("link")
    if len(order) != len(root_el.findall("joint")):
        raise URDFError(f"{path}: joints not connected to the chain from root {roots[0]!r}")
    return links, roots[0], order


def check_payload_mass(mass, key="payload_mass") -> float:
    """The payload mass [kg] as a float; ``URDFError`` naming ``key`` unless it is a finite real
    number >= 0 (Python or numpy scalar, or a 0-d array)."""
    arr = np.asarray(mass) if not isinstance(mass, (str, bytes)) else None
    if arr is None or arr.shape != () or arr.dtype.kind not in "iuf":
        raise URDFError(f"{key}: must be a finite number >= 0 kg, got {mass!r}")
    m = float(arr)
    if not (np.isfinite(m) and m >= 0):
        raise URDFError(f"{key}: must be a finite number >= 0 kg, got {m!r}")
    return m


def check_payload_p(p, key="payload_p") -> np.ndarray:
    """The payload position (3,) [m] in the tool frame; ``URDFError`` naming ``key`` unless it is
    3 finite numbers."""
    try:
        arr = np.asarray(p, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise URDFError(f"{key}: expected 3 finite numbers [m] (payload position in the tool frame), got {p!r}")
    return arr


def load_urdf(path, tool_link=None, payload_mass=0.0, *, payload_p=(0.0, 0.0, 0.0)) -> RigidBody:
    """Load a serial-chain URDF as a ``RigidBody`` (see ``hydrojax.types``).

    Args:
        path: URDF file.
        tool_link: name of the link whose frame is the tool frame (default: the chain's last link).
        payload_mass: [kg] point mass at the tool, >= 0.
        payload_p: (3,) [m] payload position in the tool frame.
    Returns:
        RigidBody with n = number of revolute/continuous/prismatic joints; armature zeros.
    Raises:
        FileNotFoundError for a missing file, URDFError for anything unsupported or unphysical
        (a payload mass that is not a finite number >= 0, a position that is not 3 finite numbers).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"URDF file not found: {path}")
    try:
        root_el = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise URDFError(f"{path}: not well-formed XML ({err})") from None
    if root_el.tag != "robot":
        raise URDFError(f"{path}: root element is <{root_el.tag}>, expected <robot>")
    payload_mass = check_payload_mass(payload_mass)
    payload_p = check_payload_p(payload_p)
    links, root, order = _chain(root_el, path)

    types, jnames, lnames = [], [], []
    parent_R, parent_p, axes, masses, coms, inertias, q_min, q_max = ([] for _ in range(8))
    # Placement of the current link frame in the current body frame (base = body -1).
    T_R, T_p = np.eye(3), np.zeros(3)
    body = None  # inertia accumulator of the current moving body: (m, c, I)
    frame_of = {root: (-1, T_R, T_p)}  # link → (body index, R, p in that body)
    for joint in order:
        name, jtype = joint.get("name"), joint.get("type")
        child = joint.find("child").get("link")
        R_j, p_j = _origin(joint, f"joint {name!r}")
        # joint frame in the current body's frame
        R_c, p_c = T_R @ R_j, T_R @ p_j + T_p
        m, c, I = _inertial(links[child])
        if jtype == "fixed":
            if body is not None:  # merge the child link into the moving body
                body = _combine(*body, m, R_c @ c + p_c, R_c @ I @ R_c.T)
            T_R, T_p = R_c, p_c
            frame_of[child] = (len(types) - 1, T_R, T_p)
            continue
        ax_el = joint.find("axis")
        axis = _floats(ax_el.get("xyz"), 3, f"joint {name!r} <axis xyz>") if ax_el is not None else np.array([1.0, 0, 0])
        norm = np.linalg.norm(axis)
        if norm < 1e-12:
            raise URDFError(f"joint {name!r}: <axis> must be non-zero")
        lim = joint.find("limit")
        if jtype == "continuous" or lim is None:
            if jtype == "prismatic":
                raise URDFError(f"joint {name!r}: a prismatic joint needs <limit lower upper>")
            lo, hi = -np.inf, np.inf
        else:
            try:
                lo, hi = float(lim.get("lower", "0")), float(lim.get("upper", "0"))
            except ValueError:
                raise URDFError(f"joint {name!r}: <limit> lower/upper must be numbers") from None
            if not lo <= hi:
                raise URDFError(f"joint {name!r}: <limit> lower {lo} > upper {hi}")
        if body is not None:
            masses[-1], coms[-1], inertias[-1] = body
        types.append(_MOVABLE[jtype])
        jnames.append(name)
        lnames.append(child)
        parent_R.append(R_c)
        parent_p.append(p_c)
        axes.append(axis / norm)
        q_min.append(lo)
        q_max.append(hi)
        masses.append(m)
        coms.append(c)
        inertias.append(I)
        body = (m, c, I)
        T_R, T_p = np.eye(3), np.zeros(3)
        frame_of[child] = (len(types) - 1, T_R, T_p)
    if not types:
        raise URDFError(f"{path}: no revolute, continuous or prismatic joint")
    masses[-1], coms[-1], inertias[-1] = body

    tool_link = tool_link or (order[-1].find("child").get("link"))
    if tool_link not in frame_of:
        raise URDFError(f"tool link {tool_link!r} is not a link of {path}")
    tool_body, tool_R, tool_p = frame_of[tool_link]
    if tool_body != len(types) - 1:
        raise URDFError(f"tool link {tool_link!r} must be rigidly attached to the last moving link")

    f = lambda x: jnp.asarray(np.asarray(x, dtype=float))
    return RigidBody(
        joint_types=tuple(types),
        joint_names=tuple(jnames),
        link_names=tuple(lnames),
        parent_R=f(parent_R),
        parent_p=f(parent_p),
        axis=f(axes),
        mass=f(masses),
        com=f(coms),
        inertia=f(inertias),
        armature=f(np.zeros(len(types))),
        tool_R=f(tool_R),
        tool_p=f(tool_p),
        payload_mass=f(payload_mass),
        payload_p=f(payload_p),
        gravity=f([0.0, 0.0, -9.81]),
        q_min=f(q_min),
        q_max=f(q_max),
    )
