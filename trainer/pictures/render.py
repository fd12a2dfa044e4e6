"""Offscreen rendering of triangle meshes through a pinhole camera, with MuJoCo's renderer.

Frames: meshes are given in the OpenCV camera frame (x right, y down, z forward, metres), the frame
the simulation and the data sets use, and ``K`` is the usual 3x3 intrinsic matrix, so a point ``X``
projects to ``K @ X / X_z`` in pixels. Needs an OpenGL context: ``MUJOCO_GL=egl`` (Mesa's llvmpipe
works without a GPU) is the default here. MuJoCo reads ``MUJOCO_GL`` once, when it is first imported; a
process that imported MuJoCo before this module without setting it (a test session, a notebook that
imported ``simworker`` first) would otherwise get GLFW, which needs a display, so the renderer checks the
backend it is given and uses EGL when GLFW was picked by default and there is no display.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import dataclass  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from simworker.meshio import to_msh  # noqa: E402

_HEADLESS_BACKENDS = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa"}


def load_triton_first() -> None:
    """Import Triton (torch's kernel compiler, installed with CUDA builds of torch) before Mesa's
    llvmpipe draws anything: both carry LLVM, and a process in which llvmpipe has compiled a shader
    crashes (segmentation fault) when it imports Triton afterwards, which torchvision does on import
    (docs/environment.md). Imported first, both work. Nothing happens where Triton is not installed."""
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def use_headless_gl() -> str:
    """Make sure MuJoCo's renderer gets an OpenGL context without a display; returns the backend name.

    An explicit ``MUJOCO_GL`` is respected. Otherwise, if MuJoCo already chose GLFW (because it was
    imported before ``MUJOCO_GL`` was set) and no X display exists, switch its context class to EGL.
    """
    import importlib

    from mujoco.rendering.classic import gl_context

    chosen = getattr(gl_context, "_MUJOCO_GL", "")  # what MuJoCo saw at its import
    wanted = os.environ.get("MUJOCO_GL", "").lower().strip()
    if chosen in _HEADLESS_BACKENDS or (chosen and chosen == wanted):
        return chosen
    if os.environ.get("DISPLAY") and wanted in ("", "glfw"):
        return "glfw"
    backend = wanted if wanted in _HEADLESS_BACKENDS else "egl"
    gl_context.GLContext = importlib.import_module(_HEADLESS_BACKENDS[backend]).GLContext
    gl_context._MUJOCO_GL = backend
    return backend


@dataclass
class MeshSpec:
    verts: np.ndarray  # (n, 3) camera frame, metres
    faces: np.ndarray  # (m, 3)
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)


def intrinsics(width: int, height: int, fov_y_deg: float = 45.0) -> np.ndarray:
    fy = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2)
    return np.array([[fy, 0.0, width / 2], [0.0, fy, height / 2], [0.0, 0.0, 1.0]])


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 3) camera-frame points -> (n, 2) pixel coordinates (u right, v down)."""
    p = np.asarray(points_cam) @ np.asarray(K).T
    return p[:, :2] / p[:, 2:3]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, -1.0, 0.0])):
    """World->camera rotation R and translation t (x_cam = R x + t) of an OpenCV camera at ``eye``
    looking at ``target``, ``up`` being the world direction that appears up in the image."""
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = target - eye
    z = z / np.linalg.norm(z)
    y = -(up - (up @ z) * z)  # image y points down
    if np.linalg.norm(y) < 1e-9:
        y = np.cross(z, [1.0, 0.0, 0.0])
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    rot = np.stack([x, y, z])
    return rot, -rot @ eye


def _scene_xml(meshes: list[MeshSpec], K: np.ndarray, width: int, height: int, background,
               light_dir=(-0.3, 1.0, 0.8)) -> tuple[str, dict]:
    assets, mesh_xml, geom_xml = {}, [], []
    for i, m in enumerate(meshes):
        assets[f"m{i}.msh"] = to_msh(m.verts, m.faces)
        mesh_xml.append(f'<mesh name="m{i}" file="m{i}.msh"/>')
        rgba = " ".join(f"{c:g}" for c in m.rgba)
        geom_xml.append(f'<geom name="g{i}" type="mesh" mesh="m{i}" rgba="{rgba}" contype="0" conaffinity="0"/>')
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # MuJoCo cameras look along their -z with y up: the OpenCV frame is (x, -y, -z) of it.
    # The principal point is given as an offset from the image centre in pixels.
    bg = " ".join(f"{c:g}" for c in background)
    xml = f"""<mujoco>
  <visual><global offwidth="{width}" offheight="{height}"/><quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/></visual>
  <asset>{''.join(mesh_xml)}
    <texture name="bg" type="skybox" builtin="flat" rgb1="{bg}" rgb2="{bg}" width="8" height="8"/></asset>
  <worldbody>
    <light pos="0 0 0" dir="{' '.join(f'{c:.6f}' for c in light_dir)}" directional="true" diffuse="0.6 0.6 0.6"/>
    <camera name="cam" pos="0 0 0" xyaxes="1 0 0 0 -1 0" resolution="{width} {height}"
            focalpixel="{fx:.6f} {fy:.6f}" principalpixel="{width / 2 - cx:.6f} {height / 2 - cy:.6f}"
            sensorsize="{width * 1e-6:.9f} {height * 1e-6:.9f}"/>
    {''.join(geom_xml)}
  </worldbody>
</mujoco>"""
    return xml, assets


class MeshRenderer:
    """Renders lists of meshes; keeps one GL context for its lifetime (close() or use ``with``)."""

    def __init__(self, width: int = 640, height: int = 480):
        self.width, self.height = width, height
        load_triton_first()
        self.backend = use_headless_gl()
        self._renderer = None
        self._model = None

    def render(self, meshes: list[MeshSpec], K: np.ndarray, background=(1.0, 1.0, 1.0),
               segmentation: bool = False, light_dir=(-0.3, 1.0, 0.8)):
        """RGB image (H, W, 3) uint8; with ``segmentation`` also (H, W) int: the index of the mesh
        seen at each pixel, -1 for background. ``light_dir``: direction of the key light, camera frame."""
        xml, assets = _scene_xml(meshes, np.asarray(K, float), self.width, self.height, background, light_dir)
        model = mujoco.MjModel.from_xml_string(xml, assets)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = mujoco.Renderer(model, self.height, self.width)
        self._renderer.update_scene(data, camera="cam")
        rgb = self._renderer.render().copy()
        if not segmentation:
            return rgb
        self._renderer.enable_segmentation_rendering()
        self._renderer.update_scene(data, camera="cam")
        seg = self._renderer.render()
        self._renderer.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        out = np.where(types == int(mujoco.mjtObj.mjOBJ_GEOM), ids, -1).astype(np.int32)
        return rgb, out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "MeshRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def save_png(path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path, optimize=True)
