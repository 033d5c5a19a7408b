"""The URDF loader rejects what hydrojax cannot simulate, naming the offending element.

Decision: a link without ``<inertial>`` is massless (Pinocchio reads it as zero inertia) and is
accepted; only genuinely invalid inertial data (negative mass, inertia that is not positive
definite) is an error.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

import random_urdf as ru


@pytest.fixture
def URDFError():
    from hydrojax.io.urdf import URDFError

    assert issubclass(URDFError, ValueError)
    return URDFError


@pytest.mark.parametrize(
    "writer, pattern",
    [
        # the link with two children, or one of its child joints
        pytest.param(ru.write_branching, r"hub|arm_a|arm_b", id="branching-tree"),
        pytest.param(ru.write_floating_joint, r"float_joint", id="floating-joint"),
        pytest.param(ru.write_planar_joint, r"planar_joint", id="planar-joint"),
        pytest.param(ru.write_negative_mass, r"heavy_link", id="negative-mass"),
        pytest.param(ru.write_non_pd_inertia, r"wobbly_link", id="non-pd-inertia"),
        # the missing link, or the joint that names it
        pytest.param(ru.write_unknown_link, r"phantom_link|dangling_joint", id="unknown-link"),
    ],
)
def test_bad_urdf_names_the_element(tmp_path, URDFError, writer, pattern):
    import hydrojax

    path = tmp_path / f"{writer.__name__}.urdf"
    element = writer(path)
    assert re.search(pattern, element)
    with pytest.raises(URDFError, match=pattern):
        hydrojax.load_urdf(path)


def test_malformed_file_names_the_path(tmp_path, URDFError):
    import hydrojax

    path = tmp_path / "broken_robot.urdf"
    name = ru.write_malformed(path)
    with pytest.raises(URDFError, match=re.escape(name)):
        hydrojax.load_urdf(path)


def test_missing_file(tmp_path):
    import hydrojax

    path = tmp_path / "no_such_robot.urdf"
    with pytest.raises(FileNotFoundError, match=re.escape("no_such_robot.urdf")):
        hydrojax.load_urdf(path)


def test_unknown_tool_link(tmp_path, URDFError):
    import hydrojax

    path = tmp_path / "chain.urdf"
    ru.write_random_chain(path, np.random.default_rng(0), 2)
    with pytest.raises(URDFError, match="no_such_tool"):
        hydrojax.load_urdf(path, tool_link="no_such_tool")


def test_missing_inertial_is_massless_like_pinocchio(tmp_path, pin_reference):
    """Accepted, read as zero mass and inertia (dynamics parity on massless links: test_parity)."""
    import hydrojax

    path = tmp_path / "ghostly.urdf"
    name = ru.write_missing_inertial(path)
    body = hydrojax.load_urdf(path)
    i = list(body.link_names).index(name)
    assert float(body.mass[i]) == 0.0
    np.testing.assert_array_equal(np.asarray(body.inertia[i]), np.zeros((3, 3)))
    pm, _ = pin_reference(path)
    assert pm.inertias[i + 1].mass == 0.0
    assert float(body.mass[i + 1]) == pytest.approx(pm.inertias[i + 2].mass, rel=1e-12)
