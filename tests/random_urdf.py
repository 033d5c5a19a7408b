"""Random serial-chain URDFs for the Pinocchio parity tests, and small BAD URDFs for the error tests.

A helper module, not a test module (pytest does not collect it: its name does not start with
``test_``). Every number is written with ``repr`` so that both parsers read exactly the same float.

``write_random_chain`` exercises what a URDF loader must get right to match Pinocchio:

* revolute, continuous and prismatic joints, with random unit axes (mostly unaligned, sometimes
  ±x/±y/±z, which Pinocchio parses into different joint classes);
* random joint origins (xyz and rpy) and random inertial origins (xyz and rpy);
* random physically valid inertias: random principal moments satisfying the triangle inequality,
  rotated by a random rotation (so the tensor has products of inertia as well);
* ``fixed`` joints with massive links in between (merged into their parent body), also one right
  after the base (merged into the world), and sometimes a moving link without ``<inertial>``
  (massless, Pinocchio's reading) followed by a massive fixed child;
* a final fixed ``tool`` link (sometimes with mass of its own), and joint limits.
"""

from __future__ import annotations

import pathlib

import numpy as np

__all__ = [
    "write_random_chain",
    "random_inertia",
    "write_branching",
    "write_floating_joint",
    "write_planar_joint",
    "write_negative_mass",
    "write_non_pd_inertia",
    "write_missing_inertial",
    "write_unknown_link",
    "write_malformed",
]


def _f(x) -> str:
    return repr(float(x))


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) uniformly random proper rotation (QR of a Gaussian matrix, signs fixed)."""
    Q, R = np.linalg.qr(rng.standard_normal((3, 3)))
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def random_inertia(rng: np.random.Generator, mass: float) -> np.ndarray:
    """(3, 3) [kg m²] random rotational inertia about the CoM: positive definite, triangle inequality.

    The principal moments come from positive second moments s_k of a mass distribution,
    I_1 = s_2 + s_3, I_2 = s_1 + s_3, I_3 = s_1 + s_2, so I_i + I_j >= I_k holds by construction;
    a random rotation then gives products of inertia.
    """
    s = mass * rng.uniform(0.002, 0.08, size=3)  # m·(half-extent)², extents ~ 5 cm .. 30 cm
    I_principal = np.array([s[1] + s[2], s[0] + s[2], s[0] + s[1]])
    Rot = random_rotation(rng)
    I = Rot @ np.diag(I_principal) @ Rot.T
    return 0.5 * (I + I.T)


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    if rng.uniform() < 0.2:  # an aligned axis, possibly negative: other Pinocchio joint classes
        axis = np.zeros(3)
        axis[rng.integers(3)] = rng.choice([-1.0, 1.0])
        return axis
    axis = rng.standard_normal(3)
    return axis / np.linalg.norm(axis)


def _origin(rng: np.random.Generator, scale: float = 0.4) -> str:
    xyz = rng.uniform(-scale, scale, size=3)
    rpy = rng.uniform(-np.pi, np.pi, size=3) * np.array([1.0, 0.45, 1.0])  # keep pitch off ±π/2
    return f'<origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>'


def _inertial_xml(rng: np.random.Generator, mass: float, inertia: np.ndarray | None = None) -> str:
    I = random_inertia(rng, mass) if inertia is None else inertia
    return (
        "<inertial>"
        f"{_origin(rng, 0.2)}"
        f'<mass value="{_f(mass)}"/>'
        f'<inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" '
        f'iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/>'
        "</inertial>"
    )


def _link_xml(name: str, inertial: str = "") -> str:
    return f'  <link name="{name}">{inertial}</link>\n' if inertial else f'  <link name="{name}"/>\n'


def _joint_xml(name, jtype, parent, child, origin, axis=None, limit=None) -> str:
    s = f'  <joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>{origin}'
    if axis is not None:
        s += f'<axis xyz="{_vec(axis)}"/>'
    if limit is not None:
        s += f'<limit lower="{_f(limit[0])}" upper="{_f(limit[1])}" effort="1000.0" velocity="2.0"/>'
    return s + "</joint>\n"


def write_random_chain(
    path,
    rng: np.random.Generator,
    n_joints: int,
    *,
    p_fixed: float = 0.35,
    p_prismatic: float = 0.25,
    p_continuous: float = 0.2,
    p_massless: float = 0.15,
    fixed_after_base: bool | None = None,
    tool_mass: bool | None = None,
    name: str = "random_chain",
) -> dict:
    """Write a random serial chain of ``n_joints`` moving joints to ``path``; return a description.

    Links: ``base`` (with an inertial, ignored on a fixed base), moving links ``link{i}`` moved by
    joints ``joint{i}``, massive fixed links ``fixed{i}`` hung on ``link{i}`` by ``fixed_joint{i}``,
    and the final ``tool`` link hung on the last body by ``tool_joint``.

    Returns a dict: ``joint_types`` ('revolute' | 'continuous' | 'prismatic' per moving joint),
    ``joint_names``, ``link_names`` (moving links), ``fixed_links`` (names of merged links),
    ``massless_links``, ``tool_link`` ('tool').
    """
    path = pathlib.Path(path)
    if n_joints < 1:
        raise ValueError("n_joints must be >= 1")
    if fixed_after_base is None:
        fixed_after_base = bool(rng.uniform() < 0.5)
    if tool_mass is None:
        tool_mass = bool(rng.uniform() < 0.5)

    xml = [f'<?xml version="1.0"?>\n<robot name="{name}">\n']
    xml.append(_link_xml("base", _inertial_xml(rng, rng.uniform(5.0, 50.0))))
    parent = "base"
    fixed_links, massless_links = [], []
    if fixed_after_base:  # merged into the world: only shifts the first joint's placement
        xml.append(_joint_xml("base_mount", "fixed", "base", "mount", _origin(rng)))
        xml.append(_link_xml("mount", _inertial_xml(rng, rng.uniform(1.0, 20.0))))
        fixed_links.append("mount")
        parent = "mount"

    joint_types, joint_names, link_names = [], [], []
    for i in range(n_joints):
        u = rng.uniform()
        if u < p_prismatic:
            jtype = "prismatic"
            limit = (rng.uniform(-0.6, -0.05), rng.uniform(0.05, 0.6))
        elif u < p_prismatic + p_continuous:
            jtype, limit = "continuous", None
        else:
            jtype = "revolute"
            limit = (rng.uniform(-3.0, -0.3), rng.uniform(0.3, 3.0))
        jname, lname = f"joint{i}", f"link{i}"
        xml.append(_joint_xml(jname, jtype, parent, lname, _origin(rng), _random_axis(rng), limit))
        # a massless moving link only where a massive fixed child follows (keeps M positive definite)
        massless = bool(rng.uniform() < p_massless)
        has_fixed = massless or bool(rng.uniform() < p_fixed)
        if massless:
            xml.append(_link_xml(lname))
            massless_links.append(lname)
        else:
            xml.append(_link_xml(lname, _inertial_xml(rng, rng.uniform(0.5, 30.0))))
        parent = lname
        if has_fixed:
            fname = f"fixed{i}"
            xml.append(_joint_xml(f"fixed_joint{i}", "fixed", lname, fname, _origin(rng)))
            xml.append(_link_xml(fname, _inertial_xml(rng, rng.uniform(1.0, 40.0))))
            fixed_links.append(fname)
            parent = fname
        joint_types.append(jtype)
        joint_names.append(jname)
        link_names.append(lname)

    xml.append(_joint_xml("tool_joint", "fixed", parent, "tool", _origin(rng)))
    xml.append(_link_xml("tool", _inertial_xml(rng, rng.uniform(0.2, 5.0)) if tool_mass else ""))
    if tool_mass:
        fixed_links.append("tool")
    xml.append("</robot>\n")
    path.write_text("".join(xml))
    return dict(
        joint_types=joint_types,
        joint_names=joint_names,
        link_names=link_names,
        fixed_links=fixed_links,
        massless_links=massless_links,
        tool_link="tool",
    )


# ------------------------------------------------------------------------------------------------
# Bad URDFs. Each writer returns the name of the element the loader's error must name.

_SIMPLE_INERTIAL = (
    '<inertial><origin xyz="0.1 0 0" rpy="0 0 0"/><mass value="2.0"/>'
    '<inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>'
)
_LIMIT = '<limit lower="-1.0" upper="1.0" effort="100.0" velocity="1.0"/>'


def _robot(body: str) -> str:
    return f'<?xml version="1.0"?>\n<robot name="bad">\n{body}</robot>\n'


def _rev(name, parent, child, jtype="revolute", axis="0 0 1") -> str:
    lim = _LIMIT if jtype in ("revolute", "prismatic") else ""
    return (
        f'  <joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="{axis}"/>{lim}</joint>\n'
    )


def _good_link(name) -> str:
    return f'  <link name="{name}">{_SIMPLE_INERTIAL}</link>\n'


def write_branching(path) -> str:
    """A tree: link ``hub`` has two moving children (``arm_a``, ``arm_b``). Returns 'hub'."""
    body = (
        '  <link name="base"/>\n'
        + _rev("shoulder", "base", "hub")
        + _good_link("hub")
        + _rev("arm_a", "hub", "link_a")
        + _good_link("link_a")
        + _rev("arm_b", "hub", "link_b")
        + _good_link("link_b")
    )
    pathlib.Path(path).write_text(_robot(body))
    return "hub"


def _write_unsupported_joint(path, name: str, jtype: str) -> str:
    body = (
        '  <link name="base"/>\n'
        + _rev("joint0", "base", "link0")
        + _good_link("link0")
        + _rev(name, "link0", "link1", jtype=jtype)
        + _good_link("link1")
    )
    pathlib.Path(path).write_text(_robot(body))
    return name


def write_floating_joint(path) -> str:
    """A ``floating`` joint named ``float_joint``. Returns 'float_joint'."""
    return _write_unsupported_joint(path, "float_joint", "floating")


def write_planar_joint(path) -> str:
    """A ``planar`` joint named ``planar_joint``. Returns 'planar_joint'."""
    return _write_unsupported_joint(path, "planar_joint", "planar")


def _write_bad_second_link(path, name: str, mass: str, ixy: str) -> str:
    """A two-link arm whose second link ``name`` has the given mass and ixy (ixx = iyy = izz = 0.1)."""
    bad = (
        f'  <link name="{name}"><inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="0.1" ixy="{ixy}" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>\n'
    )
    body = '  <link name="base"/>\n' + _rev("joint0", "base", "link0") + _good_link("link0")
    body += _rev("joint1", "link0", name, axis="0 1 0") + bad
    pathlib.Path(path).write_text(_robot(body))
    return name


def write_negative_mass(path) -> str:
    """Link ``heavy_link`` with mass -3 kg. Returns 'heavy_link'."""
    return _write_bad_second_link(path, "heavy_link", "-3.0", "0")


def write_non_pd_inertia(path) -> str:
    """Link ``wobbly_link`` whose inertia has a negative eigenvalue (|ixy| > ixx = iyy). Returns it."""
    return _write_bad_second_link(path, "wobbly_link", "3.0", "0.5")


def write_missing_inertial(path) -> str:
    """VALID: moving link ``ghostly_link`` has no ``<inertial>`` (massless, as Pinocchio reads it),
    followed by a massive moving link, so the mass matrix stays positive definite. Returns its name."""
    body = (
        '  <link name="base"/>\n'
        + _rev("joint0", "base", "ghostly_link")
        + '  <link name="ghostly_link"/>\n'
        + _rev("joint1", "ghostly_link", "link1", axis="0.6 0 0.8")
        + _good_link("link1")
        + '  <joint name="tool_joint" type="fixed"><parent link="link1"/><child link="tool"/>'
        '<origin xyz="0.3 0 0" rpy="0 0 0"/></joint>\n'
        '  <link name="tool"/>\n'
    )
    pathlib.Path(path).write_text(_robot(body))
    return "ghostly_link"


def write_unknown_link(path) -> str:
    """Joint ``dangling_joint`` names child link ``phantom_link``, which is not defined. Returns
    'phantom_link'."""
    body = (
        '  <link name="base"/>\n'
        + _rev("joint0", "base", "link0")
        + _good_link("link0")
        + _rev("dangling_joint", "link0", "phantom_link")
    )
    pathlib.Path(path).write_text(_robot(body))
    return "phantom_link"


def write_malformed(path) -> str:
    """Not well-formed XML (unclosed tags). Returns the file's name."""
    path = pathlib.Path(path)
    path.write_text('<?xml version="1.0"?>\n<robot name="broken">\n  <link name="base">\n  <joint name=')
    return path.name
