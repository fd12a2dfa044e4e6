"""The exact mode's scenes: the hull of every hand part as posed, compiled for every job.

Parsing the scene's MJCF and handing MuJoCo the meshes as files cost a third of the exact mode's
compile. The scene is therefore kept as an ``MjSpec`` per (hand topology, object, profile): the
object's pieces stay assets that MuJoCo's asset cache serves processed, the parts' faces are set once,
and a job sets only the parts' vertices before MuJoCo compiles it. The compiled model is the one
:func:`simworker.scene.build_scene` compiles from text, array for array (tests/test_exact_scene.py),
so the labels are the same to the bit. MuJoCo's compile thread pool is off: one job's 16 small
meshes gain nothing from threads, and a worker is meant to use one core.
"""

from __future__ import annotations

import mujoco
import numpy as np

from protocol import SimProfile

from .hand import HandParts
from .objects import PreparedObject
from .scene import MESH_DIR, build_scene, part_mesh_name


class ExactHandScene:
    def __init__(self, profile: SimProfile, obj: PreparedObject, parts: HandParts, verts: np.ndarray):
        """``verts``: any posed hand of the topology (the scene's vertices are replaced per job)."""
        self.parts = parts
        meshes = [(lb, verts[idx], f) for lb, idx, f in zip(parts.labels, parts.vert_index, parts.faces)]
        scene = build_scene(profile, obj, meshes)
        hand_files = {f"{MESH_DIR}/{part_mesh_name(lb)}.msh" for lb in parts.labels}
        self.spec = mujoco.MjSpec.from_string(scene.xml, scene.assets)
        self.spec.assets = {k: v for k, v in scene.assets.items() if k not in hand_files}
        self.spec.compiler.usethread = False
        self.meshes = [self.spec.mesh(part_mesh_name(lb)) for lb in parts.labels]
        for mesh, f in zip(self.meshes, parts.faces):
            mesh.file = ""
            mesh.userface = np.asarray(f, np.int32).ravel()

    def compile(self, hand_verts: np.ndarray) -> mujoco.MjModel:
        """The job's model; raises ValueError where MuJoCo cannot compile it."""
        for mesh, idx in zip(self.meshes, self.parts.vert_index):
            mesh.uservert = np.asarray(hand_verts[idx], np.float64).ravel()
        return self.spec.compile()
