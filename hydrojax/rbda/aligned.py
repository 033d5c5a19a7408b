"""The chain in joint-aligned frames: what the recursions (RNEA, CRBA, ABA) run on.

Body i's frame is turned about its origin by a constant rotation A_i (A_i e_z = joint axis), so
that every joint moves along or about its own z axis: the motion subspace is the unit column
e_2 (revolute) or e_5 (prismatic), S·x and I·S are element picks, and the joint rotation is
C_i Rz(q_i) with a constant C_i = A_{i−1}ᵀ R0_i A_i. The joint variables, and hence every
joint-space result (M, h, τ, q̈), are the same as in the URDF's (Pinocchio's) frames; only the
body-frame coordinates of the intermediate spatial vectors change.

Representation (Featherstone, RBDA §2.8, §2.13):
  * a transform parent → child is (E (3, 3), r (3,)): E = Rᵀ rotates parent coordinates into the
    child's, r [m] is the child origin in parent coordinates; never a dense 6×6;
  * a rigid-body inertia is (m (), h (3,) = m c, Ī (3, 3) about the body origin): 10 numbers;
  * spatial vectors are (6,) [ω; v]; an inertia is a (6, 6) matrix, applied as one 6×6 product
    (the same 36 multiplications as its 3×3 blocks, one kernel instead of several), but carried
    to the parent by the block formula of ``inertia_t`` (two 3×3 rotations and a shift by r),
    not by two dense 6×6 products.
Measured against the alternatives (pure 3×3 blocks, scalars) by ``hydrojax bench``.

The constants depend on the model's arrays only, so inside a ``lax.scan`` over periods (model
closed over) XLA hoists them out of the loop; they cost nothing per period.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hydrojax import spatial
from hydrojax.rbda.common import as_body


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Chain:
    """Per body i (lists of n): constants of the joint-aligned chain (see the module docstring).

    kinds: tuple of 'R' / 'P' (static). C: (3, 3) constant rotation of joint frame i in frame
    i−1 (child axes in parent coordinates, before Rz(q)). r0: (3,) [m] joint origin in frame i−1.
    m: () [kg], h: (3,) [kg m], I: (3, 3) [kg m²] rigid inertia about the origin (payload merged
    into the last body): 10 numbers; Is: (6, 6) the same as a spatial inertia matrix.
    armature: (n,). a_grav: (6,) [0; −g] fictitious base acceleration that puts gravity in.
    """

    kinds: tuple = dataclasses.field(metadata={"static": True})
    C: list
    r0: list
    m: list
    h: list
    I: list
    Is: list
    armature: object
    a_grav: object


def axis_frame(a):
    """(3,) unit axis → (3, 3) rotation A with A e_z = a (Rodrigues from ±e_z; smooth in a away
    from the seam a_z = 0 between the two branches, exact at a = ±e_x, ±e_y, ±e_z)."""
    s = jnp.where(a[2] >= 0, 1.0, -1.0).astype(a.dtype)
    b = s * a  # b_z >= 0: rotate e_z onto b about e_z × b, then flip for s = −1
    k = spatial.cross(jnp.array([0.0, 0.0, 1.0], dtype=a.dtype), b)
    K = spatial.skew(k)
    A = jnp.eye(3, dtype=a.dtype) + K + spatial.mm(K, K) / (1.0 + b[2])
    return A * jnp.stack([jnp.ones_like(s), s, s])[None, :]  # A diag(1, s, s): e_z → s b = a


def chain(model) -> Chain:
    """The joint-aligned constants of a ``Model`` or ``RigidBody`` (host or traced arrays)."""
    body = as_body(model)
    n = body.n
    A = [axis_frame(body.axis[i]) for i in range(n)]
    C, r0, ms, hs, Is = [], [], [], [], []
    for i in range(n):
        AT_parent = jnp.eye(3, dtype=A[i].dtype) if i == 0 else A[i - 1].T
        C.append(spatial.mm(AT_parent, spatial.mm(body.parent_R[i], A[i])))
        r0.append(spatial.mv(AT_parent, body.parent_p[i]))
        m, c, Ic = body.mass[i], body.com[i], body.inertia[i]
        if i == n - 1:  # the payload point mass, merged into the last body
            cp = spatial.mv(body.tool_R, body.payload_p) + body.tool_p
            m, c, Ic = _merge(m, c, Ic, body.payload_mass, cp)
        c = spatial.mtv(A[i], c)
        Ic = spatial.mm(A[i].T, spatial.mm(Ic, A[i]))
        ms.append(m)
        hs.append(m * c)
        # Ī = I_c + m (|c|² 1 − c cᵀ): inertia about the body origin
        Is.append(Ic + m * (jnp.sum(c * c) * jnp.eye(3, dtype=c.dtype) - c[:, None] * c[None, :]))
    eye = jnp.eye(3, dtype=body.mass.dtype)
    I6 = [jnp.block([[Is[i], spatial.skew(hs[i])], [spatial.skew(hs[i]).T, ms[i] * eye]]) for i in range(n)]
    return Chain(kinds=tuple(body.joint_types), C=C, r0=r0, m=ms, h=hs, I=Is, Is=I6,
                 armature=body.armature, a_grav=jnp.concatenate([jnp.zeros_like(body.gravity), -body.gravity]))


def _merge(m1, c1, I1, m2, c2):
    """A rigid inertia (m1, CoM c1, I1 about c1) plus a point mass m2 at c2 → (m, c, I about c)."""
    m = m1 + m2
    safe = jnp.where(m > 0, m, 1.0)
    c = (m1 * c1 + m2 * c2) / safe

    def shift(mi, ci):
        d = ci - c
        return mi * (jnp.sum(d * d) * jnp.eye(3, dtype=d.dtype) - d[:, None] * d[None, :])

    return m, c, I1 + shift(m1, c1) + shift(m2, c2)


# ------------------------------------------------------------------------------------------------
# transforms (E, r) and their action on (6,) vectors and (6, 6) inertias


def joint_transform(ch: Chain, i: int, q):
    """Transform parent → child of joint i at position q (): (E (3, 3), r (3,)).

    Revolute: R = C Rz(q), E = Rz(−q) Cᵀ, whose rows are c C₀ + s C₁, c C₁ − s C₀ and C₂ (Cⱼ the
    columns of C): 12 flops and one sine/cosine, no 3×3 product; r = r0.
    Prismatic: E = Cᵀ, r = r0 + C₂ q."""
    C = ch.C[i]
    if ch.kinds[i] == "R":
        c, s = jnp.cos(q), jnp.sin(q)
        return jnp.stack([c * C[:, 0] + s * C[:, 1], c * C[:, 1] - s * C[:, 0], C[:, 2]]), ch.r0[i]
    return C.T, ch.r0[i] + C[:, 2] * q


def motion(E, r, m):
    """X m for a (6,) motion [ω; v] in parent coordinates → child: [E ω; E (v − r × ω)]
    (both rotations in one product)."""
    w = m[:3]
    x = jnp.stack([w, m[3:] - spatial.cross(r, w)])
    return jnp.sum(E[None] * x[:, None, :], axis=-1).reshape(6)


def force_t(E, r, f):
    """Xᵀ f for a (6,) force [n; f] in child coordinates → parent: [Eᵀ n + r × Eᵀ f; Eᵀ f]."""
    g = jnp.sum(E[None] * f.reshape(2, 3)[:, :, None], axis=1)
    return jnp.concatenate([g[0] + spatial.cross(r, g[1]), g[1]])


def inertia_t(E, r, M):
    """Xᵀ M X for a symmetric (6, 6) M = [[A, B], [Bᵀ, Cm]] in child coordinates → parent.

    Rotate every block (A' = Eᵀ A E, …: 2 × 108 multiplications where two dense 6×6 products
    take 432), then shift by r: Cm ← Cm', B ← B' + r× Cm', A ← A' − Y − Yᵀ − r× Cm' r× with
    Y = B' r× (every r× product is three cross products)."""
    M4 = M.reshape(2, 3, 2, 3)
    T = jnp.sum(M4[:, :, :, :, None] * E[None, None, None], axis=3)  # M E, block by block
    R = jnp.sum(E[None, :, :, None, None] * T[:, :, None], axis=1)  # Eᵀ (M E)
    A1, B1, C1 = R[0, :, 0], R[0, :, 1], R[1, :, 1]
    rC = spatial.cross(r[:, None], C1)  # r× Cm'
    Y = -spatial.cross(r[:, None], B1.T).T  # B' r× = −(r× B'ᵀ)ᵀ
    rCr = -spatial.cross(r[:, None], rC.T).T  # (r× Cm') r×
    Bn = B1 + rC
    return jnp.block([[A1 - Y - Y.T - rCr, Bn], [Bn.T, C1]])


def subspace_index(kind) -> int:
    """Index of the motion subspace in [ω; v]: 2 (revolute about z) or 5 (prismatic along z)."""
    return 2 if kind == "R" else 5


def unit(ch: Chain, i: int):
    """(6,) S_i: the unit column e_2 or e_5."""
    return jnp.zeros(6, dtype=ch.r0[i].dtype).at[subspace_index(ch.kinds[i])].set(1.0)
