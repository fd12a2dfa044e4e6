"""``trainer show``: pictures of the hand model, the objects, or both, rendered offscreen."""

from __future__ import annotations

import numpy as np
import torch

from .render import MeshRenderer, MeshSpec, intrinsics, look_at

SKIN = (0.87, 0.68, 0.58, 1.0)
OBJECT_COLOURS = [(0.30, 0.50, 0.80, 1.0), (0.85, 0.55, 0.20, 1.0), (0.35, 0.65, 0.35, 1.0), (0.75, 0.30, 0.35, 1.0),
                  (0.55, 0.45, 0.70, 1.0), (0.45, 0.60, 0.65, 1.0)]


def frame_meshes(world: list[MeshSpec], width: int, height: int, view_dir=(-0.25, 1.0, -0.45), up=(0.0, 0.0, 1.0),
                 fov_y_deg: float = 35.0, fill: float = 0.85):
    """Place a camera looking at the meshes (world frame, ``up`` shown up) from ``view_dir`` so that they
    fill the image; returns the meshes in the camera frame and K."""
    pts = np.concatenate([m.verts for m in world])
    centre = (pts.min(0) + pts.max(0)) / 2
    radius = np.linalg.norm(pts - centre, axis=1).max()
    fov = np.deg2rad(fov_y_deg) * min(1.0, width / height)
    dist = radius / np.sin(fov / 2) / fill
    d = np.asarray(view_dir, float)
    eye = centre - d / np.linalg.norm(d) * dist
    rot, t = look_at(eye, centre, np.asarray(up, float))
    cam = [MeshSpec(m.verts @ rot.T + t, m.faces, m.rgba) for m in world]
    return cam, intrinsics(width, height, fov_y_deg)


def hand_mesh(hand, pose: str, seed: int) -> np.ndarray:
    """World-frame hand vertices: fingers up (+z), palm towards the camera side."""
    g = torch.Generator().manual_seed(seed)
    if pose == "rest":
        aa = torch.zeros(1, 48)
    elif pose == "random":
        aa = hand.random_pose(1, g, global_rot=False)
    elif pose == "fist":
        aa = hand.joint_limits[..., 1].reshape(1, 45) * 0.85 if hand.joint_limits is not None else torch.zeros(1, 45)
        aa = torch.cat([torch.zeros(1, 3), aa], dim=1)
    else:
        raise ValueError(f"--pose must be rest, random or fist, got {pose!r}")
    with torch.no_grad():
        v = hand(aa).verts[0].double().numpy()
    # Model frame (procedural hand): fingers +x, palm +y. Show fingers up, palm facing -y (the camera).
    to_world = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]).T
    return v @ to_world.T


def object_grid(names: list[str], spacing_m: float = 0.03) -> list[MeshSpec]:
    """Objects standing on their base in rows; the camera looks along +y, so the tallest go to the back."""
    from ..objects import load_object

    objs = sorted((load_object(n) for n in names), key=lambda o: o.extents_m[2])
    cols = int(np.ceil(np.sqrt(len(objs) * 1.5)))
    out, y = [], 0.0
    for r in range(0, len(objs), cols):
        row = objs[r:r + cols]
        x = -(sum(o.extents_m[0] for o in row) + spacing_m * (len(row) - 1)) / 2
        depth = max(o.extents_m[1] for o in row)
        for i, o in enumerate(row):
            v = o.verts - [o.corners[0][0], (o.corners[0][1] + o.corners[-1][1]) / 2, o.corners[0][2]]
            out.append(MeshSpec(v + [x, y + depth / 2, 0.0], o.faces, OBJECT_COLOURS[(r + i) % len(OBJECT_COLOURS)]))
            x += o.extents_m[0] + spacing_m
        y += depth + spacing_m
    return out


def show(hand_kind: str | None, pose: str, objects: list[str], out: str, width: int = 640, height: int = 480,
         seed: int = 0, mano_dir: str | None = None) -> str:
    from .render import save_png

    world: list[MeshSpec] = []
    if hand_kind:
        from ..hand import load_hand

        hand = load_hand(hand_kind, mano_dir)
        world.append(MeshSpec(hand_mesh(hand, pose, seed), hand.faces.numpy(), SKIN))
    if objects:
        grid = object_grid(objects)
        if world:  # objects to the right of the hand
            hx = world[0].verts[:, 0].max() + 0.04
            lo = np.concatenate([m.verts for m in grid]).min(0)
            grid = [MeshSpec(m.verts - [lo[0] - hx, 0.0, lo[2] - world[0].verts[:, 2].min()], m.faces, m.rgba)
                    for m in grid]
        world += grid
    if not world:
        raise ValueError("nothing to show: give --hand and/or --object")
    cam, K = frame_meshes(world, width, height)
    with MeshRenderer(width, height) as r:
        img = r.render(cam, K, background=(0.96, 0.96, 0.96))
    save_png(out, img)
    return out
