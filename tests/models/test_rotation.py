"""Root orientation helpers: Euler conventions and the heading split."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from motiond.errors import SpecError
from motiond.models.rotation import (
    euler_to_matrix,
    heading_and_tilt,
    horizontal_axes,
    matrix_to_euler,
    rotate_about_up,
    split_heading,
)

angle = st.floats(-179.0, 179.0)


def _wrapped(deg: np.ndarray) -> np.ndarray:
    return (deg + 180.0) % 360.0 - 180.0


def test_xyz_is_extrinsic_x_first() -> None:
    # ASF "axis XYZ": rotate about fixed x, then y, then z, i.e. R = Rz @ Ry @ Rx.
    rx, ry, rz = 10.0, 20.0, 30.0
    expected = (
        Rotation.from_euler("z", rz, degrees=True).as_matrix()
        @ Rotation.from_euler("y", ry, degrees=True).as_matrix()
        @ Rotation.from_euler("x", rx, degrees=True).as_matrix()
    )
    np.testing.assert_allclose(euler_to_matrix(np.array([[rx, ry, rz]]), "xyz")[0], expected)


@given(st.tuples(angle, st.floats(-80.0, 80.0), angle), st.sampled_from(["xyz", "zxy", "yxz"]))
def test_euler_round_trip(angles: tuple[float, float, float], order: str) -> None:
    a = np.array([angles])
    np.testing.assert_allclose(matrix_to_euler(euler_to_matrix(a, order), order), a, atol=1e-9)


@settings(max_examples=60)
@given(st.tuples(angle, st.floats(-80.0, 80.0), angle), st.floats(-360.0, 360.0))
def test_turning_about_up_changes_heading_only(
    angles: tuple[float, float, float], turn: float
) -> None:
    r = euler_to_matrix(np.array([angles]), "xyz")
    turned = Rotation.from_euler("y", turn, degrees=True).as_matrix() @ r
    h0, tilt0 = split_heading(r, "y")
    h1, tilt1 = split_heading(turned, "y")
    # Angles are compared modulo 360: a tilt of 180 may come back as -180.
    np.testing.assert_allclose(_wrapped(tilt1 - tilt0), 0.0, atol=1e-8)
    np.testing.assert_allclose(_wrapped(h1 - h0 - turn), 0.0, atol=1e-8)


def test_heading_recomposes() -> None:
    r = euler_to_matrix(np.array([[25.0, 70.0, -40.0], [170.0, 5.0, 160.0]]), "xyz")
    heading, tilt = split_heading(r, "y")
    back = Rotation.from_euler("YXZ", np.column_stack([heading, tilt]), degrees=True).as_matrix()
    np.testing.assert_allclose(back, r, atol=1e-12)


@pytest.mark.parametrize("up", ["x", "y", "z"])
def test_rotate_about_up_matches_matrix(up: str) -> None:
    u, v = horizontal_axes(up)
    axis = {"x": 0, "y": 1, "z": 2}
    vec3 = np.zeros(3)
    vec3[axis[u]], vec3[axis[v]] = 1.5, -0.5
    r = Rotation.from_euler(up, 33.0, degrees=True).as_matrix() @ vec3
    got = rotate_about_up(np.array([[1.5, -0.5]]), np.array([33.0]), up)[0]
    np.testing.assert_allclose(got, [r[axis[u]], r[axis[v]]], atol=1e-12)


def test_bad_order_and_axis_are_reported() -> None:
    with pytest.raises(SpecError, match="x, y and z once each"):
        euler_to_matrix(np.zeros((1, 3)), "xxz")
    with pytest.raises(SpecError, match="up_axis"):
        split_heading(np.eye(3)[None], "w")
    with pytest.raises(SpecError, match="x, y and z once each"):
        heading_and_tilt(np.zeros((1, 3)), "xyy", "y")
    with pytest.raises(SpecError, match="up_axis"):
        heading_and_tilt(np.zeros((1, 3)), "xyz", "w")


@pytest.mark.parametrize("order", ["xyz", "zyx", "yxz", "xzy"])
@pytest.mark.parametrize("up", ["y", "z", "x"])
def test_closed_form_heading_equals_scipy(order: str, up: str) -> None:
    angles = np.random.default_rng(0).uniform(-180.0, 180.0, size=(2000, 3))
    heading, tilt = heading_and_tilt(angles, order, up)
    want_heading, want_tilt = split_heading(euler_to_matrix(angles, order), up)
    ok = np.abs(want_tilt[:, 0]) < 89.0  # away from the tilt singularity
    turn = (heading - want_heading + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(turn[ok], 0.0, atol=1e-10)
    np.testing.assert_allclose(tilt[ok], want_tilt[ok], atol=1e-10)
