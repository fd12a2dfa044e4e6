"""Pictures of the physics: a configuration before and after simulation, from the camera and from a
view turned 90 degrees about gravity, as a PNG (the paper's Figure 1, e-h) and an animated GIF.

The run is the simulation profile's, re-played here in-process with MuJoCo on the scene the workers
build (so what is drawn is what was simulated), recording the object's pose every few steps.
"""

from __future__ import annotations

import numpy as np

from protocol import DEFAULT_PROFILE_NAME, HandTopology, ObjectMesh, SimJob, get_profile

from .render import MeshRenderer, MeshSpec, intrinsics, look_at

SKIN = (0.87, 0.68, 0.58, 1.0)
OBJECT = (0.30, 0.55, 0.85, 1.0)
GHOST = (0.30, 0.55, 0.85, 0.35)


def simulate_frames(hand_verts, faces, parts, obj_verts, obj_faces, rot, trans, profile_name=DEFAULT_PROFILE_NAME,
                    every_steps: int = 4):
    """Object poses (R, t) from the initial state to the end of the run, every ``every_steps`` steps,
    and the final displacement: the profile's own run (``simworker.run.run_profile``), observed."""
    from simworker.engine import Simulator
    from simworker.run import object_qpos_slice, quat_to_rot, run_profile

    profile = get_profile(profile_name)
    sim = Simulator()
    topo = HandTopology(faces, parts)
    mesh = ObjectMesh(obj_verts, obj_faces)
    sim.add_hand_topology(topo)
    sim.add_object(mesh)
    job = SimJob.of("render", hand_verts=hand_verts, hand=topo, obj=mesh, obj_rot=rot, obj_trans=trans,
                    profile=profile)
    model = sim.export_scene(job).compile()
    qs = object_qpos_slice(model)
    frames = []

    def record(step: int, data) -> None:
        if step % every_steps == 0 or step == profile.n_steps:
            q = data.qpos[qs]
            frames.append((quat_to_rot(q[3:]), q[:3].copy()))

    rollout = run_profile(model, profile, np.asarray(rot, float), np.asarray(trans, float), observer=record)
    return frames, float(np.linalg.norm(rollout.final_trans_m - np.asarray(trans, float)))


def _views(points: np.ndarray, size: int):
    """Two cameras: the original one (identity, fitted intrinsics) and one turned 90 degrees about
    the gravity axis (+y) around the scene, both keeping gravity pointing down in the image."""
    centre = (points.min(0) + points.max(0)) / 2
    radius = np.linalg.norm(points - centre, axis=1).max() * 1.6
    dist = radius / np.tan(np.deg2rad(20))  # fits the scene in the 40-degree field of view
    views = []
    for yaw in (0.0, np.pi / 2):  # the camera's own direction (+z), then turned about gravity
        d = np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        r, t = look_at(centre - d * dist, centre, np.array([0.0, -1.0, 0.0]))  # -y up: gravity points down
        views.append((r, t))
    return views, intrinsics(size, size, 40.0)


def render_configuration(hand_verts, faces, parts, obj, rot, trans, png, gif=None, size: int = 320,
                         profile_name: str = DEFAULT_PROFILE_NAME) -> float:
    """Write the before/after picture (and the GIF); returns the simulated displacement in metres.
    ``obj``: an ObjectModel or anything with ``verts`` and ``faces`` (canonical frame)."""
    from PIL import Image, ImageDraw

    frames, sd = simulate_frames(hand_verts, faces, parts, obj.verts, obj.faces, rot, trans, profile_name)
    stable = sd < get_profile(profile_name).stable_threshold_m
    pts = np.concatenate([hand_verts] + [obj.verts @ r.T + t for r, t in (frames[0], frames[-1])])
    views, K = _views(pts, size)

    def draw(r_obj, t_obj, ghost: bool, renderer):
        tiles = []
        for rv, tv in views:
            meshes = [MeshSpec(hand_verts @ rv.T + tv, faces, SKIN)]
            if ghost:
                r0, t0 = frames[0]
                meshes.append(MeshSpec((obj.verts @ r0.T + t0) @ rv.T + tv, obj.faces, GHOST))
            meshes.append(MeshSpec((obj.verts @ r_obj.T + t_obj) @ rv.T + tv, obj.faces, OBJECT))
            tiles.append(renderer.render(meshes, K, background=(0.97, 0.97, 0.97)))
        return np.concatenate(tiles, axis=1)

    with MeshRenderer(size, size) as renderer:
        before = draw(*frames[0], False, renderer)
        after = draw(*frames[-1], True, renderer)
        grid = Image.fromarray(np.concatenate([before, after], axis=0))
        d = ImageDraw.Draw(grid)
        d.text((6, 6), "before: camera view", fill=(0, 0, 0))
        d.text((size + 6, 6), "before: turned 90 deg about gravity", fill=(0, 0, 0))
        d.text((6, size + 6), f"after 0.2 s: SD {100 * sd:.1f} cm ({'stable' if stable else 'unstable'})",
               fill=(0, 0, 0))
        grid.save(png, optimize=True)
        if gif:
            imgs = [Image.fromarray(draw(r, t, False, renderer)).resize((size, size // 2)) for r, t in frames[::2]]
            imgs[0].save(gif, save_all=True, append_images=imgs[1:], duration=80, loop=0, optimize=True)
    return sd


def render_from_configs(configs: str, index: int, out: str, gif: str | None = None, profile: str = DEFAULT_PROFILE_NAME):
    from simworker.configs import load_configs

    b = load_configs(configs)
    if not 0 <= index < len(b):
        raise ValueError(f"--index {index} out of range: the file has {len(b)} configurations")
    return render_configuration(b.hand_verts[index], b.topology.faces, b.topology.parts, b.object,
                                b.obj_rot[index], b.obj_trans[index], out, gif, profile_name=profile)

