"""Parity of ``hydrojax.dynamics`` with Pinocchio, on the built-in arm and on random serial chains.

Reference: Pinocchio built from the same URDF (``hydrojax.reference.pinocchio``), with the same payload
and armature, a fresh ``pin.Data`` per call, on seeded random states nudged away from symmetric
poses. Bound: max relative error <= 1e-9 in float64 (see conftest.py), per quantity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.reference.pinocchio import QUANTITIES, batched_quantities, compare, quantities, sample_states
from random_urdf import write_random_chain

TOL = 1e-9
SAMPLES = 8  # random states per random chain

# (seed, n_joints, payload, armature): random chains of 1 to 7 joints
CHAINS = [
    (227, 3, True, True),  # also the chain of the jit / vmap / gradient tests below
    (101, 1, True, False),
    (102, 2, False, True),
    (104, 4, False, False),
    (105, 5, True, True),
    (107, 7, False, True),
]


def _chain_id(case):
    seed, n, payload, armature = case
    return f"n{n}-seed{seed}" + ("-payload" if payload else "") + ("-armature" if armature else "")


def _load_chain(tmp_path_factory, case):
    """(body, path, description) of a random chain written from ``case``, payload/armature applied."""
    import hydrojax

    seed, n, payload, armature = case
    rng = np.random.default_rng(seed)
    path = tmp_path_factory.mktemp("chains") / f"chain_{_chain_id(case)}.urdf"
    info = write_random_chain(path, rng, n)
    kw = {}
    if payload:
        kw = dict(payload_mass=float(rng.uniform(5.0, 50.0)), payload_p=tuple(rng.uniform(-0.3, 0.3, size=3)))
    body = hydrojax.load_urdf(path, tool_link="tool", **kw)
    if armature:
        body = body.replace(armature=jnp.asarray(rng.uniform(0.1, 5.0, size=n)))
    return body, path, info


def _describe(info) -> str:
    return (
        f"joints {info['joint_types']}, merged fixed links {info['fixed_links']}, "
        f"massless links {info['massless_links']}"
    )


def _assert_parity(result: dict, what: str):
    assert set(result) == set(QUANTITIES)
    bad = [
        f"  {k}: max rel err {e['max_rel']:.3e} (max abs {e['max_abs']:.3e})"
        for k, e in result.items()
        if not e["max_rel"] <= TOL
    ]
    assert not bad, f"hydrojax vs Pinocchio on {what}, relative bound {TOL:g}:\n" + "\n".join(bad)


@pytest.fixture(scope="module", params=CHAINS, ids=_chain_id)
def chain(request, tmp_path_factory):
    return _load_chain(tmp_path_factory, request.param)


@pytest.fixture(scope="module")
def arm(builtin_urdf):
    import hydrojax

    return hydrojax.default_arm(), builtin_urdf


# ------------------------------------------------------------------------------------------------
# Values


def test_parity_builtin_arm(arm):
    model, urdf = arm
    assert float(model.body.payload_mass) > 0.0, "the built-in arm carries its payload"
    result = compare(model, urdf, n_samples=16, seed=0)
    _assert_parity(result, f"built-in arm {urdf.name} (payload {float(model.body.payload_mass):g} kg, armature N² J_m)")


@pytest.mark.slow
def test_parity_random_chain(chain):
    body, path, info = chain
    result = compare(body, path, n_samples=SAMPLES, seed=7)
    _assert_parity(result, f"{path.name} ({_describe(info)})")


def test_loader_merges_fixed_joints_like_pinocchio(chain, pin_reference):
    """Per body: mass, CoM lever, inertia about the CoM, joint placement, tool placement."""
    import hydrojax

    body, path, info = chain
    bare = hydrojax.load_urdf(path)  # no payload: Pinocchio's own inertias
    pm, fid = pin_reference(path)
    assert bare.n == pm.nv == len(info["joint_names"])
    assert tuple(bare.joint_names) == tuple(pm.names[1:]), f"{path.name}: joint order"
    expected_types = tuple("P" if t == "prismatic" else "R" for t in info["joint_types"])
    assert tuple(bare.joint_types) == expected_types, f"{path.name}: joint types"
    np.testing.assert_array_equal(np.asarray(bare.armature), np.zeros(bare.n), err_msg="armature after loading")
    for i in range(bare.n):
        Y, X = pm.inertias[i + 1], pm.jointPlacements[i + 1]
        where = f"{path.name} body {i} ({bare.link_names[i]}; {_describe(info)})"
        np.testing.assert_allclose(float(bare.mass[i]), Y.mass, rtol=1e-12, atol=1e-12, err_msg=f"mass, {where}")
        np.testing.assert_allclose(np.asarray(bare.com[i]), Y.lever, rtol=1e-10, atol=1e-12, err_msg=f"com, {where}")
        np.testing.assert_allclose(
            np.asarray(bare.inertia[i]), Y.inertia, rtol=1e-10, atol=1e-12, err_msg=f"inertia about CoM, {where}"
        )
        np.testing.assert_allclose(
            np.asarray(bare.parent_R[i]), X.rotation, rtol=0, atol=1e-12, err_msg=f"parent_R, {where}"
        )
        np.testing.assert_allclose(
            np.asarray(bare.parent_p[i]), X.translation, rtol=0, atol=1e-12, err_msg=f"parent_p, {where}"
        )
    for name in info["massless_links"]:
        i = list(bare.link_names).index(name)
        assert pm.inertias[i + 1].mass > 0.0  # its fixed child was merged into it
    tool = pm.frames[fid].placement
    np.testing.assert_allclose(np.asarray(bare.tool_R), tool.rotation, atol=1e-12, err_msg=f"tool_R, {path.name}")
    np.testing.assert_allclose(np.asarray(bare.tool_p), tool.translation, atol=1e-12, err_msg=f"tool_p, {path.name}")


@pytest.mark.slow
def test_mass_matrix_symmetric_positive_definite(chain):
    body, path, _ = chain
    states = [jnp.asarray(x) for x in sample_states(body, SAMPLES, seed=7)]
    M = np.asarray(batched_quantities(body, *states)["M"])  # the parity test's compiled program
    scale = np.abs(M).max()
    asym = np.abs(M - np.swapaxes(M, 1, 2)).max()
    assert asym <= 1e-13 * scale, f"M not symmetric on {path.name}: max |M - Mᵀ| = {asym:.3e}"
    eig_min = np.linalg.eigvalsh(M).min()
    assert eig_min > 0.0, f"M not positive definite on {path.name}: min eigenvalue {eig_min:.3e}"


# ------------------------------------------------------------------------------------------------
# Transformations: jit, vmap, gradients


@pytest.fixture(scope="module")
def chain3(tmp_path_factory):
    # continuous, revolute, prismatic joints; fixed links after the base, mid-chain and a massive tool
    return _load_chain(tmp_path_factory, CHAINS[0])


@pytest.mark.slow
def test_jit_and_vmap_match_unbatched_calls(chain3):
    """jit(vmap) of every dynamics function (through the bridge's quantities) == unbatched eager calls."""
    body, path, _ = chain3
    states = [jnp.asarray(x) for x in sample_states(body, SAMPLES, seed=7)]
    batched = batched_quantities(body, *states)  # compiled once (shared with the parity test)
    for s in (0, SAMPLES - 1):
        eager = quantities(body, *(x[s] for x in states))
        for name in QUANTITIES:
            e = np.asarray(eager[name])
            np.testing.assert_allclose(
                np.asarray(batched[name][s]), e, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(e).max())),
                err_msg=f"{name}: jit(vmap) differs from the unbatched eager call, {path.name}, state {s}",
            )


def test_model_is_traced_not_static(chain3):
    """A perturbed model (new masses) reuses the compiled function: no retrace, different values."""
    from hydrojax import dynamics as dyn

    body, _, _ = chain3
    traces = []

    def f(model, q):
        traces.append(None)  # runs once per trace
        return dyn.mass_matrix(model, q)

    jf = jax.jit(f)
    q = jnp.asarray(sample_states(body, 1, seed=5)[0][0])
    M1 = jf(body, q)
    M2 = jf(body.replace(mass=body.mass * 1.1, com=body.com + 0.01), q + 0.01)
    assert len(traces) == 1, f"mass_matrix retraced {len(traces)} times for a perturbed model"
    assert not np.allclose(np.asarray(M1), np.asarray(M2))


def _check_gradient(model, seed, what):
    """jacfwd == jacrev == central finite differences of forward_dynamics w.r.t. q (rel 1e-6)."""
    from hydrojax import dynamics as dyn

    q, v, _, tau = (jnp.asarray(x[0]) for x in sample_states(model.body if hasattr(model, "body") else model, 1, seed))
    n = q.shape[0]
    f = lambda q: dyn.forward_dynamics(model, q, v, tau=tau)
    h = 1e-6
    E = jnp.eye(n)

    @jax.jit
    def all_derivatives(q):  # one compiled program: both AD modes and the 2n perturbed evaluations
        fd = (jax.vmap(f)(q + h * E) - jax.vmap(f)(q - h * E)) / (2 * h)  # row k: d f / d q_k
        return jax.jacfwd(f)(q), jax.jacrev(f)(q), fd.T

    J_fwd, J_rev, J_fd = (np.asarray(x) for x in all_derivatives(q))
    assert np.all(np.isfinite(J_fwd)) and np.all(np.isfinite(J_rev)), f"non-finite d(aba)/dq on {what}"
    scale = np.abs(J_fd).max()
    err_fr = np.abs(J_fwd - J_rev).max() / scale
    err_fd = np.abs(J_fwd - J_fd).max() / scale
    assert err_fr <= 1e-9, f"d(aba)/dq on {what}: jacfwd vs jacrev rel err {err_fr:.3e}"
    assert err_fd <= 1e-6, f"d(aba)/dq on {what}: jacfwd vs central finite differences rel err {err_fd:.3e}"


@pytest.mark.slow
def test_forward_dynamics_gradient_wrt_q(chain3):
    body, path, _ = chain3
    _check_gradient(body, 9, path.name)


@pytest.mark.slow
def test_forward_dynamics_gradient_builtin_arm(arm):
    model, urdf = arm
    _check_gradient(model, 2, f"built-in arm {urdf.name}")


def test_spatial_cross_products_equal_featherstone_matrices():
    """cross_motion / cross_force against crm(v) = [[ω×, 0], [v×, ω×]] and crf(v) = −crm(v)ᵀ
    built from skew matrices (RBDA eq. 2.31-2.32)."""
    from hydrojax import spatial

    rng = np.random.default_rng(7)
    for _ in range(5):
        v, m = (jnp.asarray(rng.normal(size=6)) for _ in range(2))
        W, V = np.asarray(spatial.skew(v[:3])), np.asarray(spatial.skew(v[3:]))
        crm = np.block([[W, np.zeros((3, 3))], [V, W]])
        np.testing.assert_allclose(np.asarray(spatial.cross_motion(v, m)), crm @ np.asarray(m), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(np.asarray(spatial.cross_force(v, m)), -crm.T @ np.asarray(m), rtol=1e-14, atol=1e-14)


def test_xform_equals_its_definition():
    """xform(R, p) = [[E, 0], [−E p×, E]] with E = Rᵀ (RBDA eq. 2.24), and X maps a point
    velocity the way the rigid-body motion does: v_child = E (v − p × ω)."""
    from hydrojax import spatial

    rng = np.random.default_rng(3)
    for _ in range(5):
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        p = rng.normal(size=3)
        E = R.T
        want = np.block([[E, np.zeros((3, 3))], [-E @ np.asarray(spatial.skew(jnp.asarray(p))), E]])
        got = np.asarray(spatial.xform(jnp.asarray(R), jnp.asarray(p)))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
        w, v = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(got @ np.concatenate([w, v]), np.concatenate([E @ w, E @ (v - np.cross(p, w))]), atol=1e-13)


def test_aligned_transforms_equal_dense_plucker_products():
    """The (E, r) actions of the recursions against the dense 6×6 Plücker transform X = xform(R, r):
    motion = X m, force_t = Xᵀ f, inertia_t = Xᵀ M X for a random symmetric M (RBDA §2.8)."""
    from hydrojax import spatial
    from hydrojax.rbda import aligned as al

    rng = np.random.default_rng(11)
    for _ in range(5):
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        r = rng.normal(size=3)
        X = np.asarray(spatial.xform(jnp.asarray(R), jnp.asarray(r)))
        E = jnp.asarray(R.T)
        m, f = rng.normal(size=6), rng.normal(size=6)
        G = rng.normal(size=(6, 6))
        M = G @ G.T
        np.testing.assert_allclose(np.asarray(al.motion(E, jnp.asarray(r), jnp.asarray(m))), X @ m, atol=1e-13)
        np.testing.assert_allclose(np.asarray(al.force_t(E, jnp.asarray(r), jnp.asarray(f))), X.T @ f, atol=1e-13)
        np.testing.assert_allclose(np.asarray(al.inertia_t(E, jnp.asarray(r), jnp.asarray(M))), X.T @ M @ X,
                                   rtol=1e-13, atol=1e-12 * np.abs(X.T @ M @ X).max())


@pytest.mark.parametrize("axis", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (0.3, -0.4, 0.866), (0.6, 0.0, -0.8)])
def test_axis_frame_is_a_rotation_onto_the_joint_axis(axis):
    """aligned.axis_frame(a): a proper rotation (AᵀA = 1, det 1) whose third column is a."""
    from hydrojax.rbda import aligned as al

    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    A = np.asarray(al.axis_frame(jnp.asarray(a)))
    np.testing.assert_allclose(A.T @ A, np.eye(3), atol=1e-15)
    assert abs(np.linalg.det(A) - 1.0) < 1e-14
    np.testing.assert_allclose(A[:, 2], a, atol=1e-15)


@pytest.mark.slow
def test_two_joint_test_arm_is_the_built_in_arm_with_its_wrist_locked():
    """The tests' two-joint arm (tests/cases.py) is the built-in arm with joints 3-6 held at the
    nominal posture: the same mass matrix block, gravity and bias forces of joints 1-2, and tool
    pose, at random positions and speeds of the two joints."""
    from cases import q_nominal, two_joint_arm
    from hydrojax.arm import default_arm
    from hydrojax.dynamics import bias_forces, mass_matrix
    from hydrojax.rbda.kinematics import tool_pose

    full, two = default_arm(), two_joint_arm()
    assert two.n == 2 and two.body.joint_types == full.body.joint_types[:2]
    rng = np.random.default_rng(4)
    for _ in range(4):
        q = np.asarray(q_nominal()).copy()
        q[:2] += rng.uniform(-0.3, 0.3, 2)
        v = np.zeros(6)
        v[:2] = rng.normal(0, 0.2, 2)
        q2, v2 = jnp.asarray(q[:2]), jnp.asarray(v[:2])
        np.testing.assert_allclose(mass_matrix(two, q2), mass_matrix(full, jnp.asarray(q))[:2, :2], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(bias_forces(two, q2, v2), bias_forces(full, jnp.asarray(q), jnp.asarray(v))[:2],
                                   rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(tool_pose(two, q2), tool_pose(full, jnp.asarray(q)), rtol=0, atol=1e-12)
    for name in ("D", "N", "V_t", "beta_e", "B_m"):
        np.testing.assert_array_equal(getattr(two.hyd, name), getattr(full.hyd, name)[:2], err_msg=name)
