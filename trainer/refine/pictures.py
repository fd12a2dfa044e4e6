"""Pictures of a refinement: a sheet of before/after renders of chosen samples, each with its simulated
displacement before and after and how far the refinement moved the hand and the object.

The samples shown: the largest gains (unstable before, stable after, the largest drop in SD first), one
kept as it was (the search found nothing better than the input) and one still unstable (the largest SD
after). Each tile is the configuration as given (hand in skin, object in blue) with the object's pose
after the profile's 0.2 s run drawn over it, ghosted: a stable grasp shows one object, an unstable one two.
Every run is re-played in-process (trainer/pictures/render_sim.py), so the picture shows what was simulated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol import get_profile

TILE_PX = 260


def chosen_samples(report: dict, n_gains: int = 3) -> list[tuple[int, str]]:
    """(row, why) of the samples a sheet shows, from a refinement's report (trainer/refine/run.py)."""
    before, after = np.asarray(report["stable_before"], bool), np.asarray(report["stable_after"], bool)
    drop = np.nan_to_num(report["sd_before_m"] - report["sd_after_m"], nan=-np.inf)
    gained = np.flatnonzero(~before & after)
    out = [(int(i), "gained") for i in gained[np.argsort(-drop[gained], kind="stable")][:n_gains]]
    kept = np.flatnonzero(np.asarray(report["kept_input"], bool))
    if len(kept):
        out.append((int(kept[0]), "kept as it was"))
    still = np.flatnonzero(~after)
    if len(still):
        out.append((int(still[np.argmax(np.nan_to_num(report["sd_after_m"][still], nan=-1.0))]), "still unstable"))
    return out


def _tile(renderer, hand_verts, faces, parts, obj, rot, trans, profile: str, size: int) -> tuple[np.ndarray, float]:
    """One configuration from the camera, the object after the run drawn over it; and the run's SD (m)."""
    from ..pictures.render import MeshSpec
    from ..pictures.render_sim import GHOST, OBJECT, SKIN, _views, simulate_frames

    frames, sd = simulate_frames(hand_verts, faces, parts, obj.verts, obj.faces, rot, trans, profile)
    (r0, t0), (r1, t1) = frames[0], frames[-1]
    pts = np.concatenate([hand_verts, obj.verts @ r0.T + t0, obj.verts @ r1.T + t1])
    views, K = _views(pts, size)
    rv, tv = views[0]  # the camera's own view
    meshes = [MeshSpec(hand_verts @ rv.T + tv, faces, SKIN), MeshSpec((obj.verts @ r0.T + t0) @ rv.T + tv, obj.faces, OBJECT)]
    if sd >= get_profile(profile).stable_threshold_m:  # where it went: ghosted
        meshes.append(MeshSpec((obj.verts @ r1.T + t1) @ rv.T + tv, obj.faces, GHOST))
    return renderer.render(meshes, K, background=(0.97, 0.97, 0.97)), sd


def refinement_sheet(before: dict, after: dict, report: dict, table, path, profile: str = "deepsimho-v1",
                     n_gains: int = 3, size: int = TILE_PX) -> Path | None:
    """Write the sheet (PNG) of a refinement: ``before`` and ``after`` PREDICTIONS dicts of the same rows,
    their ``report``, the ObjectTable of their objects; the SDs printed are the ones re-simulated for the
    picture with ``profile``. None when there is nothing to show."""
    from PIL import Image, ImageDraw

    from ..pictures.render import MeshRenderer

    rows = chosen_samples(report, n_gains)
    if not rows:
        return None
    faces, parts = np.asarray(before["hand_faces"]), np.asarray(before["hand_parts"])
    head = 22
    sheet = Image.new("RGB", (2 * size, len(rows) * (size + head)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    with MeshRenderer(size, size) as renderer:
        for k, (i, why) in enumerate(rows):
            obj = table.model_of(str(before["obj_name"][i]))
            sds = []
            for col, p in enumerate((before, after)):
                img, sd = _tile(renderer, np.asarray(p["hand_verts"][i], np.float64), faces, parts, obj,
                                np.asarray(p["obj_rot"][i], np.float64), np.asarray(p["obj_trans"][i], np.float64),
                                profile, size)
                sheet.paste(Image.fromarray(img), (col * size, k * (size + head) + head))
                sds.append(sd)
            moved = (f"object moved {report['obj_moved_mm'][i]:.1f} mm, turned {report['obj_turned_deg'][i]:.1f} deg; "
                     f"hand {report['hand_moved_mm'][i]:.1f} mm")
            draw.text((4, k * (size + head) + 4),
                      f"#{i} {why}: SD {100 * sds[0]:.1f} -> {100 * sds[1]:.1f} cm; {moved}", fill=(0, 0, 0))
            draw.text((4, k * (size + head) + head + 2), "before", fill=(90, 90, 90))
            draw.text((size + 4, k * (size + head) + head + 2), "after", fill=(90, 90, 90))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path, optimize=True)
    return path
