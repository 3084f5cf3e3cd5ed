"""Root orientation: Euler angles to matrices, and heading split off the rest.

A person's heading (rotation about the vertical axis) says where they face,
not what they do, so recognition removes it. Dropping the root's Euler angle
about the vertical axis is not enough: with CMU's extrinsic ``xyz`` order the
middle angle saturates at +-90 deg and the other two flip by 180 deg when the
heading passes +-90 deg. Decomposing the rotation matrix as
``R = R_up(heading) @ R_a(tilt_a) @ R_b(tilt_b)`` instead gives a heading that
turns freely and two tilt angles that do not depend on it.

:func:`euler_to_matrix` and :func:`split_heading` go through scipy's
``Rotation``; :func:`heading_and_tilt` is the closed form of the two
composed, in plain numpy, which the daemon's many-stream preprocessing
(:class:`~motiond.models.multistream.MultiStreamPreprocessor`) runs per frame.
"""

from __future__ import annotations

import warnings
from typing import Final

import numpy as np

from motiond.errors import SpecError
from motiond.types import FloatArray

__all__ = [
    "AXIS_INDEX",
    "HEADING_SEQUENCES",
    "euler_to_matrix",
    "heading_and_tilt",
    "horizontal_axes",
    "matrix_to_euler",
    "rotate_about_up",
    "split_heading",
]

# scipy is imported inside the functions that use it: the daemon's per-frame
# path runs the closed form (heading_and_tilt) and never calls them, so
# ``motiond serve`` starts without loading scipy.

#: Intrinsic axis sequence (up, a, b) of the heading decomposition for each up axis.
HEADING_SEQUENCES = {"y": "YXZ", "z": "ZYX", "x": "XZY"}
#: Column of each world axis in (x, y, z) coordinates.
AXIS_INDEX: Final = {"x": 0, "y": 1, "z": 2}

#: A 3x3 matrix of (N,) arrays, with exact 0.0 and 1.0 constants where those are known.
_Matrix = list[list[FloatArray | float]]


def _check_order(order: str) -> str:
    order = order.lower()
    if len(order) != 3 or sorted(order) != ["x", "y", "z"]:
        raise SpecError(
            f"rotation order must name x, y and z once each (e.g. 'xyz'), got {order!r}; "
            "a root needs all three rotation channels"
        )
    return order


def _heading_sequence(up_axis: str) -> str:
    try:
        return HEADING_SEQUENCES[up_axis]
    except KeyError:
        raise SpecError(
            f"up_axis must be one of {sorted(HEADING_SEQUENCES)}, got {up_axis!r}"
        ) from None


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

    sequence = _heading_sequence(up_axis)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        angles = Rotation.from_matrix(matrices).as_euler(sequence, degrees=True)
    return angles[:, 0], angles[:, 1:]


def _elementary(axis: int, cos: FloatArray, sin: FloatArray) -> _Matrix:
    """Right-handed rotations about world ``axis`` (0, 1, 2), as a :data:`_Matrix`."""
    m: _Matrix = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    i, j = (axis + 1) % 3, (axis + 2) % 3
    m[axis][axis] = 1.0
    m[i][i] = m[j][j] = cos
    m[i][j] = -sin
    m[j][i] = sin
    return m


def _product(a: _Matrix, b: _Matrix, entries: list[tuple[int, int]]) -> _Matrix:
    """Entries ``(row, col)`` of ``a @ b``, skipping the products by known 0 and 1.

    The few products that are not by 0 or 1 cost far less than a (N, 3, 3)
    ``matmul`` of stacked 3x3 matrices (figures: docs/decisions.md).
    """
    out: _Matrix = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    for r, c in entries:
        total: FloatArray | float = 0.0
        for k in range(3):
            x, y = a[r][k], b[k][c]
            if (isinstance(x, float) and x == 0.0) or (isinstance(y, float) and y == 0.0):
                continue
            if isinstance(x, float) and x == 1.0:
                term = y
            elif isinstance(y, float) and y == 1.0:
                term = x
            else:
                term = x * y
            total = term if isinstance(total, float) and total == 0.0 else total + term
        out[r][c] = total
    return out


def heading_and_tilt(
    angles_deg: FloatArray, order: str, up_axis: str
) -> tuple[FloatArray, FloatArray]:
    """Closed-form ``split_heading(euler_to_matrix(angles_deg, order), up_axis)``.

    Plain numpy, no scipy, and only the five matrix entries the angles need:
    the daemon's per-frame form of the root's heading split.

    Parameters
    ----------
    angles_deg : (N, 3) float array
        Extrinsic Euler angles in degrees, in application order ``order``.
    order : str
        E.g. ``"xyz"`` for ``R = Rz @ Ry @ Rx``.
    up_axis : {"y", "z", "x"}

    Returns
    -------
    heading : (N,) float array
        Degrees in [-180, 180].
    tilt : (N, 2) float array
        Degrees. Both agree with the scipy path to ~1e-12 deg away from the
        tilt singularity (body's last axis vertical).
    """
    order = _check_order(order)
    sequence = _heading_sequence(up_axis)
    n = angles_deg.shape[0]
    rad = np.deg2rad(np.asarray(angles_deg, dtype=np.float64).T.reshape(3, n))
    cos, sin = np.cos(rad), np.sin(rad)
    first, second, third = (AXIS_INDEX[a] for a in order)
    everything = [(r, c) for r in range(3) for c in range(3)]
    inner = _product(
        _elementary(second, cos[1], sin[1]), _elementary(first, cos[0], sin[0]), everything
    )
    # Intrinsic (i, j, k) = HEADING_SEQUENCES[up]: R = R_i(h) R_j(a) R_k(b). The
    # textbook Tait-Bryan solution, with e = +1 for a cyclic (i, j, k).
    i, j, k = (AXIS_INDEX[a] for a in sequence.lower())
    e = 1.0 if (j - i) % 3 == 1 else -1.0
    rot = _product(
        _elementary(third, cos[2], sin[2]), inner, [(i, i), (i, j), (i, k), (j, k), (k, k)]
    )
    r_ii, r_ij, r_ik, r_jk, r_kk = (
        np.broadcast_to(rot[r][c], (n,)) for r, c in ((i, i), (i, j), (i, k), (j, k), (k, k))
    )
    heading = np.rad2deg(np.arctan2(-e * r_jk, r_kk))
    tilt = np.empty((n, 2))
    np.arctan2(e * r_ik, np.hypot(r_ii, r_ij), out=tilt[:, 0])
    np.arctan2(-e * r_ij, r_ii, out=tilt[:, 1])
    return heading, np.rad2deg(tilt, out=tilt)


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
