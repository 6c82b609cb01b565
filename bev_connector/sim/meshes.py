"""Triangle meshes of oriented boxes: every object of the simulated town (buildings, vehicles, RSU pole) is one.

The same vertices and faces feed the radio scene (Sionna RT), the LiDAR ray caster and the RGB renderer, so the
three always see identical geometry.
"""

from __future__ import annotations

import numpy as np

# Corner signs (x, y, z) of the unit box; corner k sits at centre + R @ (signs[k] * size / 2).
_CORNER_SIGNS = np.array(
    [
        [-1, -1, -1],
        [+1, -1, -1],
        [+1, +1, -1],
        [-1, +1, -1],
        [-1, -1, +1],
        [+1, -1, +1],
        [+1, +1, +1],
        [-1, +1, +1],
    ],
    dtype=np.float64,
)

# 12 triangles, counter-clockwise seen from outside, so normals point outwards.
BOX_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2],  # bottom (z-)
        [4, 5, 6], [4, 6, 7],  # top (z+)
        [0, 1, 5], [0, 5, 4],  # y-
        [2, 3, 7], [2, 7, 6],  # y+
        [1, 2, 6], [1, 6, 5],  # x+
        [3, 0, 4], [3, 4, 7],  # x-
    ],
    dtype=np.int32,
)  # fmt: skip


def box_corners(center: np.ndarray, size: np.ndarray, yaw: float) -> np.ndarray:
    """The 8 corners of a box rotated by `yaw` about the vertical axis.

    Args:
        center: `[3]` box centre in the world frame (metres).
        size: `[3]` length (along the box's own x), width (y), height (z).
        yaw: rotation about +z in radians (counter-clockwise seen from above).

    Returns:
        `[8, 3]` float64 corners in the order of `_CORNER_SIGNS`.
    """
    center = np.asarray(center, dtype=np.float64).reshape(3)
    size = np.asarray(size, dtype=np.float64).reshape(3)
    if np.any(size <= 0):
        raise ValueError(f"box size must be positive (length, width, height), got {size.tolist()}")
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[cos_yaw, -sin_yaw, 0.0], [sin_yaw, cos_yaw, 0.0], [0.0, 0.0, 1.0]])
    local = _CORNER_SIGNS * (size / 2.0)
    return local @ rotation.T + center


def box_mesh(center: np.ndarray, size: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed triangle mesh of an oriented box.

    Args:
        center: `[3]` box centre (world frame, metres).
        size: `[3]` length, width, height.
        yaw: rotation about +z in radians.

    Returns:
        `(vertices [8, 3] float32, faces [12, 3] int32)`; faces index into vertices, normals point outwards.
    """
    return box_corners(center, size, yaw).astype(np.float32), BOX_FACES.copy()


def boxes_array_mesh(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of many boxes given in the dataset layout.

    Args:
        boxes: `[M, 7]` rows `cx, cy, cz, length, width, height, yaw` (cz = box centre).

    Returns:
        `(vertices [M, 8, 3] float32, faces [12, 3] int32)` shared by every box.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    vertices = (
        np.stack([box_corners(b[:3], b[3:6], float(b[6])) for b in boxes])
        if len(boxes)
        else np.zeros((0, 8, 3))
    )
    return vertices.astype(np.float32), BOX_FACES.copy()


def write_ply(path: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary little-endian PLY mesh (the format Mitsuba's `ply` plug-in loads).

    Args:
        path: output file.
        vertices: `[V, 3]` float positions.
        faces: `[F, 3]` int triangle indices.
    """
    vertices = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_records = np.zeros(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_records["n"] = 3
    face_records["idx"] = faces
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vertices.tobytes())
        handle.write(face_records.tobytes())
