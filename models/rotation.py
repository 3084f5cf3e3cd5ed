"""Root orientation: Euler angles to matrices, and heading split off the rest.

A person's heading (rotation about the vertical axis) says where they face,
not what they do, so recognition removes it. Dropping the root's Euler angle
about the vertical axis is not enough: with CMU's extrinsic ``xyz`` order the
middle angle saturates at +-90 deg and the other two flip by 180 deg when the
heading passes +-90 deg. Decomposing the rotation matrix as
``R = R_up(heading) @ R_a(tilt_a) @ R_b(tilt_b)`` instead gives a heading that
turns freely and two tilt angles that do not depend on it.
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import NDArray

from motiond.errors import SpecError

FloatArray = NDArray[np.float64]

# scipy is imported inside the functions that use it: the daemon's per-frame
# path has closed forms of these (models/multistream.py) and never calls them,
# so ``motiond serve`` starts without loading scipy.

#: Intrinsic axis sequence (up, a, b) of the heading decomposition for each up axis.
HEADING_SEQUENCES = {"y": "YXZ", "z": "ZYX", "x": "XZY"}


def _check_order(order: str) -> str:
    order = order.lower()
    if len(order) != 3 or sorted(order) != ["x", "y", "z"]:
        raise SpecError(
            f"rotation order must name x, y and z once each (e.g. 'xyz'), got {order!r}; "
            "a root needs all three rotation channels"
        )
    return order


def euler_to_matrix(angles_deg: FloatArray, order: str) -> FloatArray:
    """Rotation matrices from Euler angles.

    Parameters
    ----------
    angles_deg : (T, 3) float array
        Angles in degrees, in the axes' application order (``order``).
    order : str
        Extrinsic application order: ``"xyz"`` means ``R = Rz @ Ry @ Rx``
        (rotate about fixed x first).

    Returns
    -------
    (T, 3, 3) float array
    """
    from scipy.spatial.transform import Rotation

    angles = np.asarray(angles_deg, dtype=np.float64).reshape(-1, 3)
    # scipy's lower-case sequences are extrinsic, exactly this convention.
    matrices: FloatArray = Rotation.from_euler(
        _check_order(order), angles, degrees=True
    ).as_matrix()
    return matrices


def matrix_to_euler(matrices: FloatArray, order: str) -> FloatArray:
    """Inverse of :func:`euler_to_matrix`: (T, 3, 3) -> (T, 3) degrees."""
    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: scipy picks one solution
        angles: FloatArray = Rotation.from_matrix(matrices).as_euler(
            _check_order(order), degrees=True
        )
    return angles


def split_heading(matrices: FloatArray, up_axis: str = "y") -> tuple[FloatArray, FloatArray]:
    """Split rotations into heading and the two remaining tilt angles.

    Parameters
    ----------
    matrices : (T, 3, 3) float array
        Root rotation matrices in world axes.
    up_axis : {"y", "z", "x"}
        The world's vertical axis.

    Returns
    -------
    heading : (T,) float array
        Rotation about ``up_axis`` in degrees, in (-180, 180].
    tilt : (T, 2) float array
        The two intrinsic angles after the heading (for ``up_axis="y"``:
        about x, then about z), in degrees. Rotating the whole motion about
        the vertical axis changes ``heading`` only. They are singular only
        where the body's last axis (``z`` for CMU) points straight up or down.
    """
    from scipy.spatial.transform import Rotation

    try:
        sequence = HEADING_SEQUENCES[up_axis]
    except KeyError:
        raise SpecError(
            f"up_axis must be one of {sorted(HEADING_SEQUENCES)}, got {up_axis!r}"
        ) from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        angles = Rotation.from_matrix(matrices).as_euler(sequence, degrees=True)
    return angles[:, 0], angles[:, 1:]


def rotate_about_up(vectors: FloatArray, angle_deg: FloatArray, up_axis: str = "y") -> FloatArray:
    """Rotate horizontal 2-vectors by ``angle_deg`` about the vertical axis.

    Parameters
    ----------
    vectors : (T, 2) float array
        Horizontal components in the cyclic order after ``up_axis``
        (for ``"y"``: (z, x); see :func:`horizontal_axes`).
    angle_deg : (T,) float array

    Returns
    -------
    (T, 2) float array
    """
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    u, v = vectors[:, 0], vectors[:, 1]
    # For the cyclic pair (u, v) after the up axis, a right-handed rotation about up
    # maps u -> u cos + ..., v -> ...: (u, v) -> (u c - v s, u s + v c).
    out: FloatArray = np.stack([u * c - v * s, u * s + v * c], axis=1)
    return out


def horizontal_axes(up_axis: str) -> tuple[str, str]:
    """The two horizontal axes, in the cyclic order after ``up_axis`` ((z, x) for y)."""
    order = "xyz"
    i = order.index(up_axis)
    return order[(i + 1) % 3], order[(i + 2) % 3]
