"""Refinement under every front door: :func:`refine_rows` is the one refinement (the search of
:mod:`trainer.refine.search`, DeepSim's descent of :mod:`trainer.refine.descent`, or both);
:func:`refine` calls it with tensors, :func:`refine_predictions` with a PREDICTIONS file
(trainer/evaluation/predictions.py) and returns a :class:`RefineResult`, the refined file, its per-sample report and
the summary; :func:`save_refined` writes what ``trainer refine`` writes."""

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


def rows_of(pred: dict, table, articulation=None, pivot: np.ndarray | None = None, ids: np.ndarray | None = None) -> Rows:
    """The rows of a checked PREDICTIONS dict (trainer/evaluation/predictions.py), ``table`` its ObjectTable;
    ``pivot`` (N, 3) the hand's root where the file has no joints (default: the vertices' mean); ``ids``
    (N,) the rows' ids in the whole set where these are a shard of it (their generators' seeds)."""
    rows = Rows.of(pred["hand_verts"], pred.get("joints3d"), pred["obj_rot"], pred["obj_trans"],
                   [table.model_of(n) for n in pred["obj_name"]], np.array([table.index[str(n)] for n in pred["obj_name"]]),
                   articulation)
    if pivot is not None:
        rows.pivot = np.asarray(pivot, np.float64)
    if ids is not None:
        rows.ids = np.asarray(ids, np.int64)
    return rows


REPORT_KEYS = ("sd_before_m", "stable_before", "sd_after_m", "stable_after", "obj_moved_mm", "obj_turned_deg",
               "hand_moved_mm", "hand_turned_deg", "fingers_curl_deg", "joints_moved_mm", "simulations", "kept_input",
               "cost_before_cm", "cost_after_cm", "drive_stable_after", "audit_unrepaired", "predicted_sd_before_m",
               "predicted_sd_after_m")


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


def make_screen(surrogate, table, topology: HandTopology, opts: SearchOptions, obj_index: np.ndarray) -> Screen:
    """The surrogate (a name, a file or a loaded Surrogate) as a Screen of candidates of rows whose objects
    are ``obj_index`` in ``table``, after checking it can read this hand (its parts; another mesh than its
    template is read through the template's points) and was trained on the driving profile
    (SurrogateError otherwise)."""
    from ..deepsim.surrogates import Surrogate, load_surrogate

    s = surrogate if isinstance(surrogate, Surrogate) else load_surrogate(surrogate)
    s.check(topology.faces, topology.parts, opts.profile)
    return Screen(s, s.features(table, topology), np.asarray(obj_index), get_profile(opts.profile).sd_cap_m / CM)


def wrist_of(verts: np.ndarray, topology: HandTopology, hand=None, surrogate=None) -> np.ndarray | None:
    """(N, 3) the wrist joint of hand meshes without joints, regressed from their vertices: by ``hand``'s
    joint regressor (a hand model of this mesh), else by the surrogate's template on its points; None when
    neither is known (the search then turns the hand about its vertices' mean)."""
    if hand is not None and hand.n_verts == topology.n_verts:
        return np.einsum("v,nvc->nc", hand.j_regressor[0].double().numpy(), np.asarray(verts, np.float64))
    if surrogate is not None:
        return surrogate.wrist(verts, surrogate.hand_points(topology))
    return None


def _moved_parameters(pred: dict, art, d: np.ndarray, layout: Layout, pivot: np.ndarray) -> dict:
    """The hand's parameters after the answer's moves (the curls, then the root's turn and shift about the
    ``pivot``), for a file that carries them: the model's mesh of the new parameters is the old one moved."""
    import torch

    n = len(d)
    pose = art.pose.copy()
    curl = layout.curl(d)
    if curl is not None:
        pose = art.curled(np.arange(n), curl).numpy()
    trans = art.trans.copy()
    if layout.root:
        turn = _rotvec(d[:, 9:12])
        pose[:, 0] = Rotation.from_matrix(turn @ _rotvec(pose[:, 0])).as_rotvec()
        with torch.no_grad():  # the model's root joint before its translation
            j0 = art.hand(torch.zeros(n, 48), torch.as_tensor(art.betas, dtype=torch.float32)).joints16[:, 0].double().numpy()
        trans = np.einsum("kij,kj->ki", turn, j0 + trans - pivot) + pivot + d[:, 6:9] - j0
    return {"hand_pose": pose.astype(pred["hand_pose"].dtype).reshape(pred["hand_pose"].shape),
            "hand_trans": trans.astype(pred["hand_trans"].dtype)}


@dataclass
class _Refined:
    """What :func:`refine_rows` found: the answers' moves, the moved rows, the report and the summary."""

    d: np.ndarray
    moved: object  # search.Moved
    report: dict
    summary: dict


def refine_rows(rows: Rows, topology: HandTopology, table, opts: SearchOptions, labels=None, *, screen=None,
                progress=None) -> _Refined:
    """The one refinement under every front door (:func:`refine`, :func:`refine_predictions`, ``trainer
    refine``): rows searched through ``labels`` (trainer/refine/search.py), from the input or from DeepSim's
    answer (``opts.starts_from``; trainer/refine/descent.py); at a budget of 0, DeepSim's answer alone,
    scored (the input and the answer, two simulations a sample, the input kept where the answer scores
    worse) when ``labels`` is given, else reported as predicted only."""
    t0 = time.perf_counter()
    if screen is not None:  # with a surrogate, the search starts from DeepSim's answer unless told otherwise
        opts = opts.with_surrogate()
    for name in (opts.profile, opts.score_profile):
        if labels is not None and needs_rest_pose(name) and topology.rest_verts is None:
            raise ValueError(f"profile {name} moves the hand's parts rigidly from its rest pose: the predictions need "
                             "'hand_rest_verts' (V, 3), or choose deepsimho-v1")
    lay, n = opts.layout, len(rows.verts)
    if opts.starts_from == "deepsim" and screen is None:
        raise ValueError("starting from DeepSim's answer (a budget of 0, or start='deepsim') needs a surrogate")
    if opts.budget > 0 and labels is None:
        raise ValueError(f"a budget of {opts.budget} simulations needs a label service (labels=...); a budget of 0 "
                         "is DeepSim's descent alone")
    descent = None
    if opts.starts_from == "deepsim":
        from .descent import descend

        descent = descend(rows, screen, opts)
    if labels is not None:
        labels.add_assets(topology, *table.assets())
    if opts.budget > 0:
        s = search(labels, rows, topology, opts, progress, screen, None if descent is None else descent["d"])
    elif labels is not None:
        s = score_answers(labels, rows, topology, opts, descent["d"], progress)
    else:
        s = None
    d = descent["d"] if s is None else s["d"]
    m = rows.move(np.arange(n), d, lay)
    report, summary = _report(rows, opts, s, d, descent)
    summary["wall_s"] = time.perf_counter() - t0
    summary["s_per_sample"] = summary["wall_s"] / n
    if screen is not None:
        summary["surrogate"] = _surrogate_summary(screen, s, n, opts)
    return _Refined(d, m, report, summary)


def score_answers(labels, rows: Rows, topology: HandTopology, opts: SearchOptions, d: np.ndarray, progress=None) -> dict:
    """The scoring profile's simulations of the input and of the answer ``d`` (N, dims) of every row, the
    input kept where the answer scores worse on the objective: the part of :func:`search` that follows the
    search, for answers found without one (DeepSim's descent at a budget of 0)."""
    from .search import Simulator, proximity_cm, sd_cm

    n, lay = len(d), opts.layout
    sim = Simulator(labels, rows, topology, progress)
    score = get_profile(opts.score_profile)
    moves = np.stack([np.zeros_like(d), d], 1)  # (n, 2, dims)
    flat = np.repeat(np.arange(n), 2)
    mv = rows.move(flat, moves.reshape(2 * n, -1), lay)
    res = sim.run_moved(flat, mv, score, f"score{opts.seed}-deepsim", final=True)
    cost = (sd_cm(res, score) + proximity_cm(moves.reshape(2 * n, -1), opts, mv.fingers_sq_cm2)).reshape(n, 2)
    keep = cost[:, 1] > cost[:, 0]
    return {"d": np.where(keep[:, None], 0.0, d), "before": res[::2], "after": [res[2 * i + (0 if k else 1)] for i, k in enumerate(keep)],
            "answer_scored": res[1::2], "answer_drive_stable": np.full(n, False), "keep_input": keep,
            "cost_before_cm": cost[:, 0], "cost_after_cm": np.where(keep, cost[:, 0], cost[:, 1]),
            "simulations": np.full(n, 2), "unrepaired": sim.unrepaired, "drive_simulated": False}


def _report(rows: Rows, opts: SearchOptions, s: dict | None, d: np.ndarray, descent: dict | None) -> tuple[dict, dict]:
    """The per-sample report (REPORT_KEYS) and the summary of the answers ``d``: simulated where ``s`` (the
    search's or :func:`score_answers`'s) has the scores, else NaN with the predicted figures beside."""
    n, lay, art = len(d), opts.layout, rows.articulation
    rigid = d[:, :12] if lay.root else np.concatenate([d[:, :6], np.zeros((n, 6))], 1)  # the hand's columns: 0
    curl = lay.curl(d) if lay.fingers else np.zeros((n, N_FINGER_DIMS))
    joints_moved = (np.zeros(n) if art is None or not np.any(curl)
                    else 1e3 * np.linalg.norm(art.displacement(np.arange(n), curl)[1], axis=-1).mean(1))
    score = get_profile(opts.score_profile)
    sd = lambda res: np.array([r.displacement_m if r.status == STATUS_OK else score.sd_cap_m for r in res])  # noqa: E731
    nan = np.full(n, np.nan)
    if s is not None:
        simulated = {"sd_before_m": sd(s["before"]), "stable_before": stable_flags(s["before"]),
                     "sd_after_m": sd(s["after"]), "stable_after": stable_flags(s["after"]),
                     "simulations": s["simulations"], "kept_input": s["keep_input"],
                     "cost_before_cm": s["cost_before_cm"], "cost_after_cm": s["cost_after_cm"],
                     "drive_stable_after": s["answer_drive_stable"],
                     # the audit: a row whose scored label came from a quarantined worker and could not be
                     # simulated again (its SD counts as the cap; the summary's "unrepaired", a non-zero exit)
                     "audit_unrepaired": np.array([is_unrepaired(a) or is_unrepaired(b)
                                                   for a, b in zip(s["before"], s["after"])])}
    else:
        simulated = {"sd_before_m": nan, "stable_before": np.zeros(n, bool), "sd_after_m": nan,
                     "stable_after": np.zeros(n, bool), "simulations": np.zeros(n, int), "kept_input": ~np.any(d, 1),
                     "cost_before_cm": descent["cost_before_cm"], "cost_after_cm": descent["cost_after_cm"],
                     "drive_stable_after": np.zeros(n, bool), "audit_unrepaired": np.zeros(n, bool)}
    report = {**simulated, "obj_moved_mm": 1e3 * np.linalg.norm(rigid[:, :3], axis=1),
              "obj_turned_deg": np.degrees(np.linalg.norm(rigid[:, 3:6], axis=1)),
              "hand_moved_mm": 1e3 * np.linalg.norm(rigid[:, 6:9], axis=1),
              "hand_turned_deg": np.degrees(np.linalg.norm(rigid[:, 9:12], axis=1)),
              "fingers_curl_deg": np.degrees(np.abs(curl).mean(1)), "joints_moved_mm": joints_moved,
              "predicted_sd_before_m": nan if descent is None else CM * descent["sd_before_cm"],
              "predicted_sd_after_m": nan if descent is None else CM * descent["sd_after_cm"]}
    mean = lambda k: float(report[k].mean())  # noqa: E731
    summary = {"n": n, "simulated": s is not None,
               **({"SR_before_pct": 100 * mean("stable_before"), "SR_after_pct": 100 * mean("stable_after"),
                   "SD_before_cm": 100 * mean("sd_before_m"), "SD_after_cm": 100 * mean("sd_after_m"),
                   "gained": int((~report["stable_before"] & report["stable_after"]).sum()),
                   "lost": int((report["stable_before"] & ~report["stable_after"]).sum())} if s is not None else
                  {"SR_before_pct": None, "SR_after_pct": None, "SD_before_cm": None, "SD_after_cm": None,
                   "gained": None, "lost": None}),
               "kept_input": int(report["kept_input"].sum()),
               **{k: mean(k) for k in ("obj_moved_mm", "obj_turned_deg", "hand_moved_mm", "hand_turned_deg",
                                       "fingers_curl_deg", "joints_moved_mm")},
               "fit_error_mm": None if art is None else float(art.fit_error_mm.mean()),
               "simulations_per_sample": mean("simulations"), "start": opts.starts_from,
               "predicted_SD_before_cm": None if descent is None else float(descent["sd_before_cm"].mean()),
               "predicted_SD_after_cm": None if descent is None else float(descent["sd_after_cm"].mean()),
               "descent_s_per_sample": None if descent is None else descent["seconds"] / n,
               "profiles_disagree_pct": None, "profiles_disagree_on_moved_pct": None,
               "unrepaired": int(report["audit_unrepaired"].sum()), "surrogate": None, "options": asdict(opts)}
    if s is not None:  # the answer as found, before the input is kept where it scores worse
        summary["SR_answer_pct"] = 100 * float(stable_flags(s["answer_scored"]).mean())
    if s is not None and s.get("drive_simulated", True):
        answered = ~s["keep_input"]
        disagree = stable_flags(s["answer_scored"]) != report["drive_stable_after"]
        summary["profiles_disagree_pct"] = 100 * float(disagree.mean())
        summary["profiles_disagree_on_moved_pct"] = 100 * float(disagree[answered].mean()) if answered.any() else 0.0
    return report, summary


def _surrogate_summary(screen: Screen, s: dict | None, n: int, opts: SearchOptions) -> dict:
    out = {"name": screen.surrogate.name, "screened_per_sample": screen.scored / n, "s_per_sample": screen.seconds / n,
           "screen_s_per_sample": screen.screen_seconds / n,
           "simulated": 0, "AE_mm": None, "simulated_stable_pct": None, "predicted_stable_pct": None}
    if s is not None and "screen_sd_cm" in s:
        p, q = np.minimum(s["screen_sd_cm"], 20.0), np.minimum(s["sim_sd_cm"], 20.0)  # cm, clamped as DeepSim's AE
        thr = 100 * get_profile(opts.profile).stable_threshold_m
        out.update(simulated=int(len(q)), AE_mm=10 * float(np.abs(p - q).mean()),
                   simulated_stable_pct=100 * float((q < thr).mean()), predicted_stable_pct=100 * float((p < thr).mean()))
    return out


def refine_predictions(pred: dict, labels, table, opts: SearchOptions | None = None, progress=None, *,
                       surrogate=None, hand=None, mano_dir=None, row_ids: np.ndarray | None = None,
                       rest: tuple[np.ndarray, str] | None = None) -> RefineResult:
    """The refined predictions, per-sample report and summary of a checked PREDICTIONS dict, searched
    through ``labels``: a :class:`~trainer.labels.service.LabelService`, a SimPool or a CachedLabeller around
    one; None at a budget of 0 (DeepSim's descent alone, nothing simulated). ``table``: the predictions'
    ObjectTable (:func:`trainer.evaluation.predictions.object_table`). ``surrogate``: a DeepSim surrogate that screens
    the candidates (``"default"``, a checkpoint file, or a loaded :class:`~trainer.deepsim.surrogates.Surrogate`);
    None searches without one. ``hand``: the hand model finger moves go through (default:
    :func:`hand_for_fingers`). A file without ``hand_rest_verts`` gets one
    (:func:`trainer.evaluation.predictions.with_rest_pose`). The refined dict is the input's with ``hand_verts``,
    ``joints3d``, ``obj_rot``, ``obj_trans`` (and, where the file has them, ``hand_pose`` and ``hand_trans``)
    replaced: a PREDICTIONS file of its own. ``row_ids``: where ``pred`` is a shard of a larger set, each row's
    index in that set; a row's answer is then the one it gets in the whole set (its candidates come from
    its own generator). ``rest``: (the rest pose, where it came from) when the caller derived it
    (:func:`trainer.evaluation.predictions.with_rest_pose`), as ``trainer refine`` does for the whole file before it
    cuts a shard, so that a shard's rest pose is the whole file's."""
    from ..evaluation.predictions import known_hand, topology as predictions_topology, with_rest_pose

    opts = opts or SearchOptions()
    labels = getattr(labels, "labeller", labels)  # a LabelService: its pool behind its label cache
    if rest is None:
        full, rest_from = with_rest_pose(pred, mano_dir)
    else:
        full, rest_from = {**pred, "hand_rest_verts": rest[0]}, rest[1]
    topology = predictions_topology(full)
    art = None
    if opts.layout.fingers:
        from .fingers import articulation_of

        art = articulation_of(pred, hand_for_fingers(pred, hand, mano_dir))
    obj_index = np.array([table.index[str(n)] for n in pred["obj_name"]])
    screen = make_screen(surrogate, table, topology, opts, obj_index) if surrogate is not None else None
    pivot = None
    if "joints3d" not in pred:
        model = hand if hand is not None else (art.hand if art is not None else known_hand(pred, mano_dir))
        pivot = wrist_of(pred["hand_verts"], topology, model, None if screen is None else screen.surrogate)
    rows = rows_of(pred, table, art, pivot, row_ids)
    r = refine_rows(rows, topology, table, opts, labels, screen=screen, progress=progress)
    out = dict(pred)
    m = r.moved
    out["hand_verts"], out["obj_rot"], out["obj_trans"] = (m.verts.astype(pred["hand_verts"].dtype),
                                                           m.obj_rot.astype(pred["obj_rot"].dtype),
                                                           m.obj_trans.astype(pred["obj_trans"].dtype))
    if m.joints is not None:
        out["joints3d"] = m.joints.astype(pred["joints3d"].dtype)
    if "hand_pose" in pred and (opts.layout.fingers or opts.layout.root):  # the parameters follow the hand's moves
        from .fingers import articulation_of

        out.update(_moved_parameters(pred, art or articulation_of(pred, hand_for_fingers(pred, hand, mano_dir)),
                                     r.d, opts.layout, rows.pivot))
    r.summary["rest_pose"] = rest_from
    return RefineResult(out, r.report, r.summary)


@dataclass
class Refined:
    """What :func:`refine` returns: the refined configurations as tensors (the input's dtype and device;
    ``joints`` None when none were given), each row's move (``moves``, numpy (N, dims): the object's
    translation and rotation vector, then the root's and the five curls as ``--moves`` names them), the
    per-sample report (REPORT_KEYS and the predicted SD) and the summary."""

    hand_verts: object
    obj_rot: object
    obj_trans: object
    joints: object
    moves: np.ndarray
    report: dict
    summary: dict


def refine(hand_verts, obj_rot, obj_trans, objects, *, hand, obj_index=None, joints=None, labels=None,
           surrogate="default", options: SearchOptions | None = None, progress=None, **option_values) -> Refined:
    """Hand-object configurations made more stable, from tensors (or arrays): the function under ``trainer
    refine``, for anyone's code.

    - ``hand_verts`` (N, V, 3), ``obj_rot`` (N, 3, 3), ``obj_trans`` (N, 3), optional ``joints`` (N, 21, 3):
      camera frame (gravity +y), metres, x = R x_obj + t.
    - ``objects``: an ObjectTable (trainer.training.batches) or a list of object names (trainer/objects); ``obj_index``
      (N,) into it (default: all the first).
    - ``hand``: the hand model of these meshes (trainer.hand: the procedural hand, MANO, any HandModel; finger
      moves go through it) or a ``protocol.HandTopology`` (faces, parts, a rest pose).
    - ``labels``: a LabelService or pool that simulates; None with a budget of 0 (DeepSim alone).
    - ``surrogate``: screens the search and drives DeepSim's descent ("default", a file, a Surrogate, None).
    - ``options`` (a SearchOptions) or its fields as keywords: ``budget`` (0: DeepSim alone), ``moves``,
      ``start`` ("input" or "deepsim"), ... (trainer/refine/options.py). The driving profile defaults to
      the surrogate's.
    """
    import torch

    from protocol import HandTopology

    from ..training.batches import ObjectTable

    table = objects if isinstance(objects, ObjectTable) else ObjectTable(list(objects))
    labels = getattr(labels, "labeller", labels)  # a LabelService: its pool behind its label cache
    ref = hand_verts
    as_np = lambda a: None if a is None else (a.detach().cpu().double().numpy() if isinstance(a, torch.Tensor)  # noqa: E731
                                              else np.asarray(a, np.float64))
    verts, rot, trans, jts = as_np(hand_verts), as_np(obj_rot), as_np(obj_trans), as_np(joints)
    n = len(verts)
    names = list(objects) if not isinstance(objects, ObjectTable) else table.names
    idx = np.zeros(n, int) if obj_index is None else np.asarray(as_np(obj_index), int).reshape(n)
    idx = np.array([table.index[str(names[k])] for k in idx])  # the caller's order -> the table's (sorted)
    sur = None
    if surrogate is not None:
        from ..deepsim.surrogates import Surrogate, load_surrogate

        sur = surrogate if isinstance(surrogate, Surrogate) else load_surrogate(surrogate)
    if options is None:
        if sur is not None:
            option_values.setdefault("profile", sur.profile)
        options = SearchOptions(**option_values)
    elif option_values:
        from dataclasses import replace

        options = replace(options, **option_values)
    if isinstance(hand, HandTopology):
        topology, model = hand, None
    else:
        topology, model = hand.topology(), hand
    art = None
    if options.layout.fingers:
        if model is None:
            raise ValueError("finger moves go through the hand model: pass hand= a hand model, not a HandTopology")
        from .fingers import fit_articulation

        art = fit_articulation(model, verts)
    screen = make_screen(sur, table, topology, options, idx) if sur is not None else None
    pivot = None if jts is not None else wrist_of(verts, topology, model, sur)
    rows = Rows.of(verts, jts, rot, trans, [table.models[k] for k in idx], idx, art)
    if pivot is not None:
        rows.pivot = pivot
    r = refine_rows(rows, topology, table, options, labels, screen=screen, progress=progress)
    back = lambda a: (torch.as_tensor(a, dtype=ref.dtype, device=ref.device)  # noqa: E731
                      if isinstance(ref, torch.Tensor) else a.astype(np.asarray(ref).dtype))
    m = r.moved
    return Refined(back(m.verts), back(m.obj_rot), back(m.obj_trans), None if m.joints is None else back(m.joints),
                   r.d, r.report, r.summary)


def format_summary(s: dict) -> str:
    """The summary as a few lines for a terminal."""
    moves = s["options"]["moves"]
    sur = s.get("surrogate")
    if s.get("simulated", True):
        head = (f"{s['n']} predictions: SR {s['SR_before_pct']:.1f}% -> {s['SR_after_pct']:.1f}% ({s['gained']} gained, "
                f"{s['lost']} lost), SD {s['SD_before_cm']:.2f} -> {s['SD_after_cm']:.2f} cm")
    else:
        head = (f"{s['n']} predictions: SR not simulated (no label service: --local-workers or --connect scores the "
                f"output); DeepSim's predicted SD {s['predicted_SD_before_cm']:.2f} -> {s['predicted_SD_after_cm']:.2f} cm")
    descent = ""
    if s.get("start") == "deepsim":
        descent = (f"DeepSim's descent first ({s['options']['descent_steps']} steps, predicted SD "
                   f"{s['predicted_SD_before_cm']:.2f} -> {s['predicted_SD_after_cm']:.2f} cm, "
                   f"{s['descent_s_per_sample']:.3f} s per sample); ")
    sims = f"{s['simulations_per_sample']:.0f} simulations per sample"
    if s.get("profiles_disagree_pct") is not None:
        sims += (f" ({s['options']['profile']} driving, {s['options']['score_profile']} scoring; they disagree on "
                 f"{s['profiles_disagree_pct']:.1f}% of the answers)")
    elif s.get("simulated", True):
        sims += f" ({s['options']['score_profile']} scoring the input and DeepSim's answer)"
    screened = ""
    if sur and sur.get("AE_mm") is not None:
        screened = (f"; surrogate {sur['name']} screened {sur['screened_per_sample']:.0f} candidates per sample "
                    f"({sur.get('screen_s_per_sample', sur['s_per_sample']):.3f} s), AE {sur['AE_mm']:.1f} mm on those simulated")
    return (head + f"; object moved {s['obj_moved_mm']:.1f} mm and turned {s['obj_turned_deg']:.1f} deg on average"
            + (f", hand {s['hand_moved_mm']:.1f} mm and {s['hand_turned_deg']:.1f} deg" if "root" in moves else "")
            + (f", fingers curled {s['fingers_curl_deg']:.1f} deg (joints moved {s['joints_moved_mm']:.1f} mm)"
               if "fingers" in moves else "")
            + f"; {s['kept_input']} inputs kept as they were\n" + descent + sims + screened
            + f"; {s['wall_s']:.1f} s in all, {s['s_per_sample']:.3f} s per sample"
            + (f"\nbusy per sample: this client {s['client_cpu_s_per_sample']:.3f} CPU-s, the workers "
               f"{s['workers_busy_s_per_sample']:.3f} s simulating ({s['workers']} workers, "
               f"{s['workers_busy_pct']:.0f}% busy)" if s.get("workers_busy_s_per_sample") is not None
               and s.get("workers_busy_pct") is not None and "client_cpu_s_per_sample" in s else "")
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
        ids = result.predictions.get("refine_row", np.arange(len(names)))  # a shard's rows: their ids in the set
        for i in range(len(names)):
            w.writerow([int(ids[i]), names[i], *(_cell(rep[k][i]) for k in REPORT_KEYS)])
    report_json.write_text(json.dumps(result.summary, indent=2, default=float) + "\n")


def _cell(v):
    if isinstance(v, (bool, np.bool_, int, np.integer)):
        return int(v)
    return f"{float(v):.6g}"
