"""Evaluation: the paper's table (MJE, MCE or SMCE, CP, PD, SD, SR, and DeepSim's AE) for a checkpoint
on a data set, or for a file of predictions.

- MJE (cm): mean distance of the 21 joints after aligning the root joints (Zimmermann & Brox).
- MCE (cm): mean distance of the 8 bounding-box corners; SMCE: the same, minimised over the object's
  symmetry rotations (Hampali et al.).
- CP, PD, SD, SR: the physics metrics of the predictions, simulated with the profile
  (``simworker.report``).
- AE (mm): DeepSim's approximation error on the predictions, |predicted SD - simulated SD|.

``PREDICTIONS.npz`` (written by ``trainer evaluate --checkpoint ... --save-predictions``, or by any
other method): ``hand_verts`` (N, V, 3), ``hand_faces`` (F, 3), ``hand_parts`` (V,), ``joints3d``
(N, 21, 3), ``obj_name`` (N,), ``obj_rot`` (N, 3, 3), ``obj_trans`` (N, 3), all camera frame, metres;
optional ground truth ``gt_joints3d``, ``gt_obj_rot``, ``gt_obj_trans`` for the accuracy metrics.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from protocol import HandTopology, SimJob, SimProfile

from .batches import ObjectTable, make_batch

TABLE_KEYS = [("MJE_cm", "MJE (cm)"), ("MCE_cm", "MCE (cm)"), ("SMCE_cm", "SMCE (cm)"), ("CP_pct", "CP (%)"),
              ("PD_cm", "PD (cm)"), ("SD_cm", "SD (cm)"), ("SR_pct", "SR (%)"), ("AE_mm", "AE (mm)")]


def predict(net, samples, table: ObjectTable, image_size: int, batch_size: int = 32) -> dict[str, np.ndarray]:
    net.eval()
    out = {k: [] for k in ("hand_verts", "joints3d", "root", "obj_rot", "obj_trans")}
    with torch.no_grad():
        for start in range(0, len(samples), batch_size):
            idx = list(range(start, min(start + batch_size, len(samples))))
            b = make_batch(samples, idx, table, image_size, 0.0, None)
            o = net(b.images, b.K)
            for k, v in (("hand_verts", o.verts), ("joints3d", o.joints), ("root", o.root), ("obj_rot", o.obj_rot),
                         ("obj_trans", o.obj_trans)):
                out[k].append(v.double().numpy())
    pred = {k: np.concatenate(v) for k, v in out.items()}
    pred["obj_name"] = np.array([s.obj_name for s in samples])
    pred["gt_joints3d"] = np.stack([s.joints3d for s in samples])
    pred["gt_obj_rot"] = np.stack([s.obj_rot for s in samples])
    pred["gt_obj_trans"] = np.stack([s.obj_trans for s in samples])
    return pred


def simulate(labeller, pred: dict, topology: HandTopology, table: ObjectTable, profile: SimProfile):
    jobs = []
    for i in range(len(pred["obj_name"])):
        obj = table.models[table.index[str(pred["obj_name"][i])]]
        jobs.append(SimJob(f"eval-{i}", pred["hand_verts"][i], topology.hash, obj.hash, pred["obj_rot"][i],
                           pred["obj_trans"][i], profile.name, profile.hash))
    return [f.result() for f in labeller.submit_many(jobs)]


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

    from protocol import get_profile

    prof = get_profile(results[0].profile) if results and results[0].profile else None
    arrays = results_to_arrays(results, prof) if prof else None
    return physics_metrics(arrays) if arrays is not None else {}


def deepsim_error(deepsim, trainer_like, pred: dict, results) -> float | None:
    """AE in mm on the predictions, or None without DeepSim."""
    if deepsim is None:
        return None
    from .models.deepsim import SD_CLAMP_M

    ok = np.array([r.status == "ok" for r in results])
    if not ok.any():
        return None
    t = lambda k: torch.tensor(pred[k][ok], dtype=torch.float32)  # noqa: E731
    idx = torch.tensor([trainer_like.table.index[str(n)] for n in pred["obj_name"][ok]])
    with torch.no_grad():
        f = trainer_like.features(t("hand_verts"), t("root"), t("obj_rot"), t("obj_trans"), idx)
        sd_hat = deepsim.predict_sd(f).numpy()
    sd = np.array([r.displacement_m for r in results])[ok]
    return 1e3 * float(np.abs(sd_hat - np.minimum(sd, SD_CLAMP_M)).mean())


def format_table(rows: dict[str, dict]) -> str:
    keys = [(k, h) for k, h in TABLE_KEYS if any(k in r and r[k] is not None for r in rows.values())]
    head = f"{'method':<22}" + "".join(f"{h:>11}" for _, h in keys)
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        cells = "".join(f"{r[k]:>11.2f}" if r.get(k) is not None and np.isfinite(r[k]) else f"{'-':>11}" for k, _ in keys)
        lines.append(f"{name:<22}{cells}")
    return "\n".join(lines)


def write_json(path: str | Path, rows: dict) -> None:
    Path(path).write_text(json.dumps(rows, indent=2) + "\n")
