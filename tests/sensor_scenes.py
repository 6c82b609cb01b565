"""Small real scenes for the sensor tests: boxes named `obj_<id>` plus a ground, loaded as a Sionna RT scene.

The scene is built the way Sionna loads XML scenes (PLY meshes with ITU radio materials, no shape merging), so the
LiDAR runs on the very object the radio solver uses.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from bev_connector.sim.llvm import ensure_llvm
from bev_connector.sim.meshes import box_mesh, write_ply

RADIO_VARIANT = "llvm_ad_mono_polarized"


def import_mitsuba_radio():
    """Mitsuba in Sionna's variant, after selecting libLLVM (returns the `mitsuba` module)."""
    ensure_llvm()
    import mitsuba as mi

    if mi.variant() != RADIO_VARIANT:
        mi.set_variant(RADIO_VARIANT)
    return mi


def sionna_box_scene(boxes: dict[int, np.ndarray], ground_half_size: float = 60.0):
    """A Sionna RT `Scene` with one concrete box per entry (`id -> [cx, cy, cz, l, w, h, yaw]`) and a ground.

    Shapes are named `obj_<id>` and `ground`; the PLY files are removed once loaded.
    """
    with tempfile.TemporaryDirectory(prefix="bev_sensor_scene_") as folder:
        return _load_box_scene(boxes, ground_half_size, folder)


def _load_box_scene(boxes: dict[int, np.ndarray], ground_half_size: float, folder: str):
    mi = import_mitsuba_radio()
    import sionna.rt as rt

    shapes = []
    for object_id, box in boxes.items():
        vertices, faces = box_mesh(box[:3], box[3:6], float(box[6]))
        path = os.path.join(folder, f"obj_{object_id}.ply")
        write_ply(path, vertices, faces)
        shapes.append((f"obj_{object_id}", path))
    g = ground_half_size
    ground_vertices = np.array([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]], dtype=np.float32)
    ground_path = os.path.join(folder, "ground.ply")
    write_ply(ground_path, ground_vertices, np.array([[0, 1, 2], [0, 2, 3]]))
    shapes.append(("ground", ground_path))
    xml = ['<scene version="2.1.0">']
    xml.append('<bsdf type="itu-radio-material" id="concrete"><string name="type" value="concrete"/>'
               '<float name="thickness" value="0.2"/></bsdf>')  # fmt: skip
    for name, path in shapes:
        xml.append(
            f'<shape type="ply" id="mesh-{name}"><string name="filename" value="{path}"/>'
            '<boolean name="face_normals" value="true"/><ref id="concrete" name="bsdf"/></shape>'
        )
    xml.append("</scene>")
    scene = rt.load_scene_from_string("\n".join(xml), merge_shapes=False)
    assert mi.variant() == RADIO_VARIANT
    return scene
