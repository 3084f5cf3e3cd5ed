"""Synthetic motions made by our own code, for tests that need small inputs."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from motiond.models.motion import Motion
from motiond.models.rotation import matrix_to_euler

JOINTS = {
    "lowerback": "xyz",
    "lfemur": "xyz",
    "ltibia": "x",
    "rhumerus": "xyz",
    "lhand": "xz",  # left out by the default 50-DOF selection
    "rtoes": "x",  # likewise
}


def walking_in_circles(
    n_frames: int = 480,
    frame_rate: float = 120.0,
    turns: float = 1.25,
    seed: int = 0,
) -> Motion:
    """A CMU-shaped motion: the root walks a circle while the joints swing.

    The heading turns through +-90 deg, so the root's extrinsic ``xyz`` Euler
    angles flip there exactly as CMU's do.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / frame_rate
    phase = 2 * np.pi * 1.0 * t  # one stride a second
    heading = 360.0 * turns * t / t[-1]
    tilt_x = 8.0 * np.sin(phase) + 3.0
    tilt_z = 4.0 * np.cos(phase)
    matrices = Rotation.from_euler(
        "YXZ", np.column_stack([heading, tilt_x, tilt_z]), degrees=True
    ).as_matrix()
    root_angles = matrix_to_euler(matrices, "xyz")
    radius = 20.0
    h = np.deg2rad(heading)
    position = np.column_stack(
        [radius * np.sin(h), 17.0 + 0.5 * np.sin(2 * phase), radius * np.cos(h)]
    )
    columns, names = (
        [position, root_angles],
        ["root.tx", "root.ty", "root.tz", "root.rx", "root.ry", "root.rz"],
    )
    for joint, order in JOINTS.items():
        for k, axis in enumerate(order):
            amp = rng.uniform(5.0, 40.0)
            columns.append(
                (amp * np.sin(phase + k + rng.uniform(0, 6)) + rng.uniform(-20, 20))[:, None]
            )
            names.append(f"{joint}.r{axis}")
    frames = np.column_stack(columns)
    orders = {"root": "xyz", **JOINTS}
    return Motion(
        frames, tuple(names), frame_rate, source="synthetic:circle", rotation_orders=orders
    )


def turned(motion: Motion, angle_deg: float, shift: tuple[float, float, float]) -> Motion:
    """The motion turned by ``angle_deg`` about the vertical (y) axis and moved by ``shift``."""
    idx = motion.index(["root.tx", "root.ty", "root.tz", "root.rx", "root.ry", "root.rz"])
    frames = motion.frames.copy()
    spin = Rotation.from_euler("y", angle_deg, degrees=True)
    order = motion.rotation_orders["root"]
    frames[:, idx[:3]] = spin.apply(frames[:, idx[:3]]) + np.asarray(shift)
    rot_cols = motion.index([f"root.r{a}" for a in order])
    matrices = (
        spin.as_matrix() @ Rotation.from_euler(order, frames[:, rot_cols], degrees=True).as_matrix()
    )
    frames[:, rot_cols] = matrix_to_euler(matrices, order)
    return motion.replace(frames=frames, source=f"{motion.source} turned {angle_deg:g}")
