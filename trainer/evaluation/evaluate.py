"""Evaluation: the paper's table (MJE, MCE or SMCE, CP, PD, SD, SR, and DeepSim's AE) for a checkpoint
on a data set, or for a file of predictions.

- MJE (cm): mean distance of the 21 joints after aligning the root joints (Zimmermann & Brox).
- MCE (cm): mean distance of the 8 bounding-box corners; SMCE: the same, minimised over the object's
  symmetry rotations (Hampali et al.).
- CP, PD, SD, SR: the physics metrics of the predictions, simulated with the profile
  (``simworker.report``). Every prediction counts: one whose simulation diverged or was refused as
  invalid is unstable, with SD at the profile's cap; ``n`` rows are scored, ``failed`` of them so, and
  ``excluded`` (jobs that could not run at all) are left out.
- AE (mm): DeepSim's approximation error on the predictions, |predicted SD - simulated SD|.

``PREDICTIONS.npz`` (written by ``trainer evaluate --checkpoint ... --save-predictions``, or by any
other method): ``hand_verts`` (N, V, 3), ``hand_faces`` (F, 3), ``hand_parts`` (V,), ``joints3d``
(N, 21, 3), ``obj_name`` (N,), ``obj_rot`` (N, 3, 3), ``obj_trans`` (N, 3), all camera frame, metres;
optional ground truth ``gt_joints3d``, ``gt_obj_rot``, ``gt_obj_trans`` for the accuracy metrics, and
``data_kind`` (a string: synthetic, dexycb or ho3d; written by ``--save-predictions``).

Objects: the procedural look-alikes (:mod:`trainer.objects`), or with a YCB root the real models. Synthetic
data's objects are the procedural ones; real data's (DexYCB, HO3D; a predictions file without
``data_kind`` whose objects are all YCB objects counts as real) are the YCB models, and scoring them
against the look-alikes is a choice the command line makes the user state (``--procedural-objects``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from protocol import DEFAULT_PROFILE_NAME, HandTopology, SimProfile, get_profile

from ..training.batches import ObjectTable, make_batch
from .predictions import check_predictions, load_predictions, object_table
from .predictions import topology as predictions_topology

TABLE_KEYS = [("MJE_cm", "MJE (cm)"), ("MCE_cm", "MCE (cm)"), ("SMCE_cm", "SMCE (cm)"), ("CP_pct", "CP (%)"),
              ("PD_cm", "PD (cm)"), ("SD_cm", "SD (cm)"), ("SR_pct", "SR (%)"), ("AE_mm", "AE (mm)"), ("n", "n"),
              ("failed", "failed"), ("excluded", "excluded")]


def _bar(total: int, desc: str, unit: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False, disable=None)  # a bar on a terminal only


def predict(net, samples, table: ObjectTable, image_size: int, batch_size: int = 32) -> dict[str, np.ndarray]:
    """The network's predictions for ``samples`` (eval mode, crops without jitter, on the network's
    device), as numpy arrays."""
    net.eval()
    dev = next(net.parameters()).device
    from scipy.spatial.transform import Rotation

    out = {k: [] for k in ("hand_verts", "joints3d", "root", "obj_rot", "obj_trans", "hand_pose", "hand_betas",
                           "hand_trans")}
    with torch.no_grad(), _bar(len(samples), "predict", "img") as bar:
        for start in range(0, len(samples), batch_size):
            idx = list(range(start, min(start + batch_size, len(samples))))
            b = make_batch(samples, idx, table, image_size, 0.0, None).to(dev)
            o = net(b.images, b.K)
            # the hand's articulation: the IK network's rotations as axis-angle, and the translation that
            # puts the model's mesh where the prediction is (hand(pose, betas, trans).verts == verts)
            untranslated = net.hand(o.hand_rot, o.betas).verts
            pose = Rotation.from_matrix(o.hand_rot.double().cpu().numpy().reshape(-1, 3, 3)).as_rotvec()
            for k, v in (("hand_verts", o.verts), ("joints3d", o.joints), ("root", o.root), ("obj_rot", o.obj_rot),
                         ("obj_trans", o.obj_trans), ("hand_betas", o.betas),
                         ("hand_trans", (o.verts - untranslated).mean(1))):
                out[k].append(v.double().cpu().numpy())
            out["hand_pose"].append(pose.reshape(len(idx), 16, 3))
            bar.update(len(idx))
    pred = {k: np.concatenate(v) for k, v in out.items()}
    pred["hand_model"] = np.array(net.hand.name)
    pred["obj_name"] = np.array([s.obj_name for s in samples])
    pred["gt_joints3d"] = np.stack([s.joints3d for s in samples])
    pred["gt_obj_rot"] = np.stack([s.obj_rot for s in samples])
    pred["gt_obj_trans"] = np.stack([s.obj_trans for s in samples])
    return pred


def simulate(labeller, pred: dict, topology: HandTopology, table: ObjectTable, profile: SimProfile):
    """The simulator's results for every prediction, in order (``labeller``: a pool or a CachedLabeller)."""
    from ..labels.jobs import jobs_of

    n = len(pred["obj_name"])
    jobs = jobs_of([f"eval-{i}" for i in range(n)], pred["hand_verts"], topology,
                   [table.model_of(name).hash for name in pred["obj_name"]], pred["obj_rot"], pred["obj_trans"], profile)
    futures = labeller.submit_many(jobs)
    with _bar(len(futures), "simulate", "cfg") as bar:
        for f in futures:
            f.add_done_callback(lambda _: bar.update(1))
        results = [f.result() for f in futures]
    # the audit's repairs before anything is scored: corrected rows, a quarantined worker's simulated again
    from ..labels.repairs import settle_rows

    return settle_rows(labeller, jobs, results, None).results


def accuracy_metrics(pred: dict, table: ObjectTable) -> dict[str, float]:
    if "gt_joints3d" not in pred:
        return {}
    j, g = pred["joints3d"], pred["gt_joints3d"]
    mje = np.linalg.norm((j - j[:, :1]) - (g - g[:, :1]), axis=-1).mean()
    idx = [table.index[str(n)] for n in pred["obj_name"]]
    corners = np.stack([table.models[i].corners for i in idx])
    pc = np.einsum("nij,nkj->nki", pred["obj_rot"], corners) + pred["obj_trans"][:, None]
    gc = np.einsum("nij,nkj->nki", pred["gt_obj_rot"], corners) + pred["gt_obj_trans"][:, None]
    mce = np.linalg.norm(pc - gc, axis=-1).mean(-1)
    smce = []
    for n, i in enumerate(idx):
        sym = table.models[i].symmetries
        gs = np.einsum("ij,sjk,ck->sci", pred["gt_obj_rot"][n], sym, corners[n]) + pred["gt_obj_trans"][n]
        smce.append(np.linalg.norm(pc[n][None] - gs, axis=-1).mean(-1).min())
    return {"MJE_cm": 100 * float(mje), "MCE_cm": 100 * float(mce.mean()), "SMCE_cm": 100 * float(np.mean(smce))}


def physics(results) -> dict[str, float]:
    from simworker.report import physics_metrics
    from simworker.results import results_to_arrays

    prof = get_profile(results[0].profile) if results and results[0].profile else None
    arrays = results_to_arrays(results, prof) if prof else None
    return physics_metrics(arrays) if arrays is not None else {}


def scored_sd(results, profile: SimProfile) -> np.ndarray:
    """Each prediction's SD as the metrics count it: simulated, or the profile's cap where the simulation
    failed (NaN only for jobs that could not run)."""
    return np.array([r.displacement_m if r.status == "ok" else (np.nan if r.status == "error" else profile.sd_cap_m)
                     for r in results])


def deepsim_error(deepsim, features, table: ObjectTable, pred: dict, results) -> float | None:
    """AE in mm on the predictions, or None without DeepSim (``features``: a DeepSimFeatures)."""
    if deepsim is None:
        return None
    from ..deepsim.models import approximation_error_m

    ok = np.array([r.status == "ok" for r in results])
    if not ok.any():
        return None
    dev = next(deepsim.parameters()).device  # the features' tables are on DeepSim's device
    t = lambda k: torch.tensor(pred[k][ok], dtype=torch.float32, device=dev)  # noqa: E731
    idx = torch.tensor([table.index[str(n)] for n in pred["obj_name"][ok]], device=dev)
    with torch.no_grad():
        f = features(t("hand_verts"), t("root"), t("obj_rot"), t("obj_trans"), idx)
        sd_hat = deepsim.predict_sd(f).cpu().numpy()
    return 1e3 * approximation_error_m(sd_hat, np.array([r.displacement_m for r in results])[ok])


def format_table(rows: dict[str, dict]) -> str:
    keys = [(k, h) for k, h in TABLE_KEYS if any(k in r and r[k] is not None for r in rows.values())]
    head = f"{'method':<22}" + "".join(f"{h:>11}" for _, h in keys)
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        cells = "".join(f"{'-':>11}" if r.get(k) is None or not np.isfinite(r[k])
                        else f"{r[k]:>11d}" if isinstance(r[k], (int, np.integer)) else f"{r[k]:>11.2f}" for k, _ in keys)
        lines.append(f"{name:<22}{cells}")
    return "\n".join(lines)


def write_json(path: str | Path, rows: dict) -> None:
    Path(path).write_text(json.dumps(rows, indent=2) + "\n")


# ------------------------------------------------------------------------------------------ whole evaluations


def evaluate_checkpoint(checkpoint, pool, data: str | None = None, split: str | None = None,
                        save_predictions: str | None = None, *, ycb_root: str | None = None,
                        procedural_objects: bool = False) -> tuple[dict, dict]:
    """(metrics, predictions) of a checkpoint (a path, or the ``factory.load_trained`` of one) on a split
    (default: its configuration's test split), simulated through ``pool``. Objects: the real models under
    ``ycb_root`` (default: the configuration's ``data.ycb_root``), the procedural ones without one or with
    ``procedural_objects``."""
    from ..training.factory import TrainedNets, load_samples, load_trained, object_table

    tr = checkpoint if isinstance(checkpoint, TrainedNets) else load_trained(checkpoint)
    cfg = tr.cfg
    if data:
        cfg.data.root = data
    if ycb_root:
        cfg.data.ycb_root = str(ycb_root)
    if procedural_objects:
        cfg.data.ycb_root = None
    samples = load_samples(cfg, split or cfg.data.test_split, cfg.data.max_test_samples)
    table = object_table(cfg, samples)
    pred = predict(tr.net, samples, table, cfg.model.image_size)
    topology = tr.hand.topology()
    pool.add_assets(topology, *table.assets())
    results = simulate(pool, pred, topology, table, get_profile(cfg.pool.profile))
    metrics = {**accuracy_metrics(pred, table), **physics(results)}
    metrics["AE_mm"] = deepsim_error(tr.deepsim, tr.features(table), table, pred, results)
    pred["sim_displacement_m"] = scored_sd(results, get_profile(cfg.pool.profile))
    if save_predictions:
        topo = tr.hand.topology()
        np.savez(save_predictions, **pred, hand_faces=topo.faces, hand_parts=topo.parts, hand_rest_verts=topo.rest_verts,
                 data_kind=np.array(cfg.data.kind))
    return metrics, pred


def evaluate_predictions(predictions, pool, profile_name: str = DEFAULT_PROFILE_NAME,
                         ycb_root: str | None = None) -> dict:
    """The table for a PREDICTIONS.npz file (a path, or its :func:`load_predictions` arrays), simulated
    through ``pool``, against the real models under ``ycb_root`` or, without one, the procedural objects."""
    pred = check_predictions(predictions) if isinstance(predictions, dict) else load_predictions(predictions)
    table = object_table(pred, ycb_root)
    topology = predictions_topology(pred)
    pool.add_assets(topology, *table.assets())
    results = simulate(pool, pred, topology, table, get_profile(profile_name))
    return {**(accuracy_metrics(pred, table) if "joints3d" in pred else {}), **physics(results)}
