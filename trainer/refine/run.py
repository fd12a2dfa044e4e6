"""Refining a PREDICTIONS file (trainer/predictions.py): :func:`refine_predictions` searches every row
(:mod:`trainer.refine.search`) and returns a :class:`RefineResult`, the refined file, its per-sample report
and the summary; :func:`save_refined` writes what ``trainer refine`` writes."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from protocol import STATUS_OK, HandTopology, get_profile

from ..labels.jobs import stable_flags
from ..labels.repairs import is_unrepaired
from .options import CM, N_FINGER_DIMS, Layout, SearchOptions
from .search import Rows, Screen, _rotvec, needs_rest_pose, search

# ------------------------------------------------------------------------------------------ PREDICTIONS in and out


def rows_of(pred: dict, table, articulation=None) -> Rows:
    """The rows of a checked PREDICTIONS dict (trainer/predictions.py), ``table`` its ObjectTable."""
    return Rows.of(pred["hand_verts"], pred.get("joints3d"), pred["obj_rot"], pred["obj_trans"],
                   [table.model_of(n) for n in pred["obj_name"]], np.array([table.index[str(n)] for n in pred["obj_name"]]),
                   articulation)


REPORT_KEYS = ("sd_before_m", "stable_before", "sd_after_m", "stable_after", "obj_moved_mm", "obj_turned_deg",
               "hand_moved_mm", "hand_turned_deg", "fingers_curl_deg", "joints_moved_mm", "simulations", "kept_input",
               "cost_before_cm", "cost_after_cm", "drive_stable_after", "audit_unrepaired")


@dataclass
class RefineResult:
    """What :func:`refine_predictions` returns: the refined PREDICTIONS dict (the input's, with the moved
    arrays replaced), the per-sample report (``REPORT_KEYS``, arrays of N) and the summary (JSON-ready)."""

    predictions: dict
    report: dict
    summary: dict


def hand_for_fingers(pred: dict, hand=None, mano_dir=None):
    """The hand model that finger moves go through: ``hand`` if given, else the one the file names
    (``hand_model``: procedural, or mano from ``mano_dir``), else the procedural hand when the file's
    topology is its. ValueError (one line) when none fits."""
    from ..hand import load_hand

    if hand is None:
        name = str(pred["hand_model"]) if "hand_model" in pred else None
        if name is None or name == "procedural":
            hand = load_hand("procedural")
            if name is None and (len(pred["hand_parts"]) != hand.n_verts
                                 or not np.array_equal(pred["hand_faces"], hand.faces.numpy())):
                raise ValueError("moving the fingers needs the hand model: the predictions have no 'hand_model' and "
                                 "their topology is not the procedural hand's (add 'hand_model', 'hand_pose', "
                                 "'hand_betas', 'hand_trans')")
        elif name.startswith("mano"):
            hand = load_hand("mano", mano_dir, side="left" if name.endswith("left") else "right")
        else:
            raise ValueError(f"'hand_model' {name!r}: unknown hand model (procedural, mano-right, mano-left)")
    if hand.n_verts != len(pred["hand_parts"]):
        raise ValueError(f"the {hand.name} hand has {hand.n_verts} vertices, the predictions {len(pred['hand_parts'])}")
    return hand


def make_screen(surrogate, pred: dict, table, topology: HandTopology, opts: SearchOptions) -> Screen:
    """The surrogate (a name, a file or a loaded Surrogate) as a Screen of these predictions' candidates,
    after checking it was trained for this hand and the driving profile (SurrogateError otherwise)."""
    from ..deepsim.surrogates import Surrogate, load_surrogate

    s = surrogate if isinstance(surrogate, Surrogate) else load_surrogate(surrogate)
    s.check(topology.faces, topology.parts, opts.profile)
    features = s.features(table, topology.faces, topology.n_verts)
    return Screen(s, features, np.array([table.index[str(n)] for n in pred["obj_name"]]),
                  get_profile(opts.profile).sd_cap_m / CM)


def _moved_parameters(pred: dict, art, d: np.ndarray, layout: Layout) -> dict:
    """The hand's parameters after the answer's moves (the curls, then the root's turn and shift about the
    pivot), for a file that carries them: the model's mesh of the new parameters is the old one moved."""
    import torch

    n = len(d)
    i = np.arange(n)
    pose = art.pose.copy()
    curl = layout.curl(d)
    if curl is not None:
        pose = art.curled(i, curl).numpy()
    trans = art.trans.copy()
    if layout.root:
        turn = _rotvec(d[:, 9:12])
        pose[:, 0] = Rotation.from_matrix(turn @ _rotvec(pose[:, 0])).as_rotvec()
        with torch.no_grad():  # the model's root joint before its translation
            j0 = art.hand(torch.zeros(n, 48), torch.as_tensor(art.betas, dtype=torch.float32)).joints16[:, 0].double().numpy()
        p = np.asarray(pred["joints3d"][:, 0] if "joints3d" in pred else pred["hand_verts"].mean(1), np.float64)
        trans = np.einsum("kij,kj->ki", turn, j0 + trans - p) + p + d[:, 6:9] - j0
    return {"hand_pose": pose.astype(pred["hand_pose"].dtype).reshape(pred["hand_pose"].shape),
            "hand_trans": trans.astype(pred["hand_trans"].dtype)}


def refine_predictions(pred: dict, labels, table, opts: SearchOptions | None = None, progress=None, *,
                       surrogate=None, hand=None, mano_dir=None) -> RefineResult:
    """The refined predictions, per-sample report and summary of a checked PREDICTIONS dict, searched
    through ``labels``: a :class:`~trainer.labels.service.LabelService`, a SimPool or a CachedLabeller around one.
    ``table``: the predictions' ObjectTable (:func:`trainer.predictions.object_table`). ``surrogate``: a
    DeepSim surrogate that screens the candidates (``"default"``, a checkpoint file, or a loaded
    :class:`~trainer.deepsim.surrogates.Surrogate`); None searches without one. ``hand``: the hand model finger
    moves go through (default: :func:`hand_for_fingers`). The refined dict is the input's with
    ``hand_verts``, ``joints3d``, ``obj_rot``, ``obj_trans`` (and, where the file has them, ``hand_pose``
    and ``hand_trans``) replaced: a PREDICTIONS file of its own."""
    opts = opts or SearchOptions()
    labels = getattr(labels, "labeller", labels)  # a LabelService: its pool behind its label cache
    t0 = time.perf_counter()
    from ..predictions import topology as predictions_topology

    topology = predictions_topology(pred)
    for name in (opts.profile, opts.score_profile):
        if needs_rest_pose(name) and topology.rest_verts is None:
            raise ValueError(f"profile {name} moves the hand's parts rigidly from its rest pose: the predictions need "
                             "'hand_rest_verts' (V, 3), or choose deepsimho-v1")
    lay = opts.layout
    art = None
    if lay.fingers:
        from .fingers import articulation_of

        art = articulation_of(pred, hand_for_fingers(pred, hand, mano_dir))
    screen = make_screen(surrogate, pred, table, topology, opts) if surrogate is not None else None
    labels.add_assets(topology, *table.assets())
    rows = rows_of(pred, table, art)
    s = search(labels, rows, topology, opts, progress, screen)
    n = len(rows.verts)
    m = rows.move(np.arange(n), s["d"], lay)
    out = dict(pred)
    out["hand_verts"], out["obj_rot"], out["obj_trans"] = (m.verts.astype(pred["hand_verts"].dtype),
                                                           m.obj_rot.astype(pred["obj_rot"].dtype),
                                                           m.obj_trans.astype(pred["obj_trans"].dtype))
    if m.joints is not None:
        out["joints3d"] = m.joints.astype(pred["joints3d"].dtype)
    if "hand_pose" in pred and (lay.fingers or lay.root):  # the file's parameters follow the hand's moves
        from .fingers import articulation_of

        out.update(_moved_parameters(pred, art or articulation_of(pred, hand_for_fingers(pred, hand, mano_dir)),
                                     s["d"], lay))
    d = s["d"]
    rigid = d[:, :12] if lay.root else np.concatenate([d[:, :6], np.zeros((n, 6))], 1)  # the hand's columns: 0
    curl = lay.curl(d) if lay.fingers else np.zeros((n, N_FINGER_DIMS))
    joints_moved = (np.zeros(n) if art is None or not np.any(curl)
                    else 1e3 * np.linalg.norm(art.displacement(np.arange(n), curl)[1], axis=-1).mean(1))
    score = get_profile(opts.score_profile)
    sd = lambda res: np.array([r.displacement_m if r.status == STATUS_OK else score.sd_cap_m for r in res])  # noqa: E731
    report = {"sd_before_m": sd(s["before"]), "stable_before": stable_flags(s["before"]),
              "sd_after_m": sd(s["after"]), "stable_after": stable_flags(s["after"]),
              "obj_moved_mm": 1e3 * np.linalg.norm(rigid[:, :3], axis=1),
              "obj_turned_deg": np.degrees(np.linalg.norm(rigid[:, 3:6], axis=1)),
              "hand_moved_mm": 1e3 * np.linalg.norm(rigid[:, 6:9], axis=1),
              "hand_turned_deg": np.degrees(np.linalg.norm(rigid[:, 9:12], axis=1)),
              "fingers_curl_deg": np.degrees(np.abs(curl).mean(1)), "joints_moved_mm": joints_moved,
              "simulations": s["simulations"], "kept_input": s["keep_input"], "cost_before_cm": s["cost_before_cm"],
              "cost_after_cm": s["cost_after_cm"], "drive_stable_after": s["answer_drive_stable"],
              # the audit: a row whose scored label came from a quarantined worker and could not be simulated
              # again (its SD counts as the cap; the summary's "unrepaired", a non-zero exit of trainer refine)
              "audit_unrepaired": np.array([is_unrepaired(a) or is_unrepaired(b)
                                            for a, b in zip(s["before"], s["after"])])}
    wall = time.perf_counter() - t0
    answered = ~s["keep_input"]
    disagree = stable_flags(s["answer_scored"]) != report["drive_stable_after"]
    mean = lambda k: float(report[k].mean())  # noqa: E731
    summary = {"n": n, "SR_before_pct": 100 * mean("stable_before"), "SR_after_pct": 100 * mean("stable_after"),
               "SD_before_cm": 100 * mean("sd_before_m"), "SD_after_cm": 100 * mean("sd_after_m"),
               "gained": int((~report["stable_before"] & report["stable_after"]).sum()),
               "lost": int((report["stable_before"] & ~report["stable_after"]).sum()),
               "kept_input": int(s["keep_input"].sum()),
               **{k: mean(k) for k in ("obj_moved_mm", "obj_turned_deg", "hand_moved_mm", "hand_turned_deg",
                                       "fingers_curl_deg", "joints_moved_mm")},
               "fit_error_mm": None if art is None else float(art.fit_error_mm.mean()),
               "simulations_per_sample": mean("simulations"), "wall_s": wall, "s_per_sample": wall / n,
               "profiles_disagree_pct": 100 * float(disagree.mean()),
               "profiles_disagree_on_moved_pct": 100 * float(disagree[answered].mean()) if answered.any() else 0.0,
               "unrepaired": int(report["audit_unrepaired"].sum()), "surrogate": None, "options": asdict(opts)}
    if screen is not None:
        p, q = np.minimum(s["screen_sd_cm"], 20.0), np.minimum(s["sim_sd_cm"], 20.0)  # cm, clamped as DeepSim's AE
        thr = 100 * get_profile(opts.profile).stable_threshold_m
        summary["surrogate"] = {"name": screen.surrogate.name, "screened_per_sample": screen.scored / n,
                                "s_per_sample": screen.seconds / n, "simulated": int(len(q)),
                                "AE_mm": 10 * float(np.abs(p - q).mean()),
                                "simulated_stable_pct": 100 * float((q < thr).mean()),
                                "predicted_stable_pct": 100 * float((p < thr).mean())}
    return RefineResult(out, report, summary)


def format_summary(s: dict) -> str:
    """The summary as a few lines for a terminal."""
    moves = s["options"]["moves"]
    sur = s.get("surrogate")
    return (f"{s['n']} predictions: SR {s['SR_before_pct']:.1f}% -> {s['SR_after_pct']:.1f}% ({s['gained']} gained, "
            f"{s['lost']} lost), SD {s['SD_before_cm']:.2f} -> {s['SD_after_cm']:.2f} cm; object moved "
            f"{s['obj_moved_mm']:.1f} mm and turned {s['obj_turned_deg']:.1f} deg on average"
            + (f", hand {s['hand_moved_mm']:.1f} mm and {s['hand_turned_deg']:.1f} deg" if "root" in moves else "")
            + (f", fingers curled {s['fingers_curl_deg']:.1f} deg (joints moved {s['joints_moved_mm']:.1f} mm)"
               if "fingers" in moves else "")
            + f"; {s['kept_input']} inputs kept as they were\n"
            f"{s['simulations_per_sample']:.0f} simulations per sample ({s['options']['profile']} driving, "
            f"{s['options']['score_profile']} scoring; they disagree on {s['profiles_disagree_pct']:.1f}% of the answers)"
            + (f"; surrogate {sur['name']} screened {sur['screened_per_sample']:.0f} candidates per sample "
               f"({sur['s_per_sample']:.3f} s), AE {sur['AE_mm']:.1f} mm on those simulated" if sur else "")
            + f"; {s['wall_s']:.1f} s in all, {s['s_per_sample']:.3f} s per sample"
            + (f"\n{s['unrepaired']} rows' labels came from a quarantined worker and could not be simulated again: "
               "marked error (refine_audit_unrepaired)" if s.get("unrepaired") else ""))


def save_refined(result: RefineResult, out, report_csv=None, report_json=None) -> None:
    """The refined predictions as a PREDICTIONS file (``out``, with the report as ``refine_*`` arrays), the
    report as CSV (default: beside it, .csv) and the summary as JSON (.json)."""
    import csv
    import json
    from pathlib import Path

    out = Path(out)
    report_csv = Path(report_csv) if report_csv else out.with_suffix(".csv")
    report_json = Path(report_json) if report_json else report_csv.with_suffix(".json")
    rep, names = result.report, result.predictions["obj_name"]
    np.savez(out, **result.predictions, **{f"refine_{k}": rep[k] for k in REPORT_KEYS})
    with open(report_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "obj_name", *REPORT_KEYS])
        for i in range(len(names)):
            w.writerow([i, names[i], *(_cell(rep[k][i]) for k in REPORT_KEYS)])
    report_json.write_text(json.dumps(result.summary, indent=2, default=float) + "\n")


def _cell(v):
    if isinstance(v, (bool, np.bool_, int, np.integer)):
        return int(v)
    return f"{float(v):.6g}"
