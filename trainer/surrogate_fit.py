"""Fitting a DeepSim surrogate offline on a label bank, and the figures that say what its error means.

- :func:`bank_features`: a surrogate's input for every row of a bank, computed once (no gradient),
  in batches, stored in float16 (positions in decimetres and distances in [-1, 1] keep 3 significant
  digits: 0.1 mm at the hand's extent).
- :func:`fit`: Adam with a cosine schedule on those features, the model kept at its best validation
  error (a validation set of other grasps than the held-out ones).
- :func:`scores`: per-sample AE (mm, targets clamped at 0.2 m), the aggregate AE (|mean predicted -
  mean simulated|, what the paper's 2.70 mm most likely is), balanced accuracy of the predicted stable
  side and the ROC AUC of the predicted SD for the stable class; :func:`constant_scores` gives the same
  for one constant prediction (the training median).
- :func:`save_surrogate`: a bank-trained DeepSim as a checkpoint that ``deepsim.init_checkpoint`` starts
  a run from (models.surrogate.load_deepsim_weights reads it).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from .models.deepsim import SD_CLAMP_M, SimTargets
from .models.surrogate import STABLE_THRESHOLD_M


def bank_features(rows, hand, features, batch: int = 256, dtype=torch.float16, progress=None) -> torch.Tensor:
    """(N, dim) features of every row of ``rows`` (a BankRows), in order."""
    out = None
    with torch.no_grad():
        for lo in range(0, len(rows), batch):
            cfg = rows.config(slice(lo, lo + batch))
            h = hand(cfg.rot, cfg.betas, cfg.trans)
            f = features(h.verts, h.joints[:, 0], cfg.obj_rot, cfg.obj_trans, cfg.obj_index).to(dtype)
            if out is None:
                out = torch.empty(len(rows), f.shape[1], dtype=dtype)
            out[lo:lo + len(f)] = f
            if progress:
                progress(len(f))
    return out


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for the ``positive`` class (ties counted half)."""
    from scipy.stats import rankdata

    pos, n_pos = positive.astype(bool), int(positive.sum())
    n_neg = len(positive) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def scores(pred_sd_m: np.ndarray, sd_m: np.ndarray, threshold_m: float = STABLE_THRESHOLD_M) -> dict:
    """What a surrogate's predictions are worth on configurations whose simulated SD is ``sd_m``."""
    ok = np.isfinite(sd_m)
    p, s = np.asarray(pred_sd_m, float)[ok], np.minimum(sd_m[ok], SD_CLAMP_M)
    stable, pred_stable = s < threshold_m, p < threshold_m
    tpr = float((pred_stable & stable).sum() / max(1, stable.sum()))
    tnr = float((~pred_stable & ~stable).sum() / max(1, (~stable).sum()))
    return {"n": int(ok.sum()), "AE_mm": 1e3 * float(np.abs(p - s).mean()),
            "AE_aggregate_mm": 1e3 * abs(float(p.mean()) - float(s.mean())),
            "balanced_acc_pct": 50 * (tpr + tnr), "auc": roc_auc(-p, stable), "stable_pct": 100 * float(stable.mean())}


def constant_scores(train_sd_m: np.ndarray, sd_m: np.ndarray) -> dict:
    """:func:`scores` of one constant prediction: the training labels' median (clamped)."""
    c = float(np.median(np.minimum(train_sd_m[np.isfinite(train_sd_m)], SD_CLAMP_M)))
    out = scores(np.full(len(sd_m), c), sd_m)
    out["auc"] = 0.5  # a constant ranks nothing
    return {**out, "constant_m": c}


def class_scores(logit: np.ndarray, sd_m: np.ndarray, threshold_m: float = STABLE_THRESHOLD_M) -> dict:
    """Balanced accuracy of a class head's side (logit > 0: stable) and the ROC AUC of its logit."""
    ok = np.isfinite(sd_m)
    stable, pred = np.minimum(sd_m[ok], SD_CLAMP_M) < threshold_m, logit[ok] > 0
    tpr = float((pred & stable).sum() / max(1, stable.sum()))
    tnr = float((~pred & ~stable).sum() / max(1, (~stable).sum()))
    return {"n": int(ok.sum()), "balanced_acc_pct": 50 * (tpr + tnr), "auc": roc_auc(logit[ok], stable)}


def predict_logit(model, feats: torch.Tensor, batch: int = 4096) -> np.ndarray:
    model.eval()
    with torch.no_grad():
        return torch.cat([model.stable_logit(feats[i:i + batch].float()) for i in range(0, len(feats), batch)]).numpy()


def predict(model, feats: torch.Tensor, batch: int = 4096) -> np.ndarray:
    model.eval()
    with torch.no_grad():
        return torch.cat([model.predict_sd(feats[i:i + batch].float()) for i in range(0, len(feats), batch)]).numpy()


def fit(model, feats: torch.Tensor, sd_m: torch.Tensor, steps: int, batch: int = 512, lr: float = 1e-3,
        weight_decay: float = 1e-4, seed: int = 0, val: tuple | None = None, eval_every: int = 250,
        say=None) -> dict:
    """Train ``model`` (a DeepSimBase) for ``steps`` Adam steps on rows of ``feats`` / ``sd_m`` (SD in
    metres), cosine learning-rate decay; with ``val`` = (features, SD), evaluated every ``eval_every``
    steps and returned at its best validation AE. Returns the history and the seconds taken."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps)))
    n, hist, best = len(feats), [], (float("inf"), None, 0)
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        model.train()
        i = torch.randint(0, n, (min(batch, n),), generator=g)
        loss = model.loss(feats[i].float(), SimTargets(sd_m[i], None, None, None))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if val is not None and (step % eval_every == 0 or step == steps):
            ae = scores(predict(model, val[0]), val[1].numpy())["AE_mm"]
            hist.append({"step": step, "loss": float(loss.detach()), "val_AE_mm": ae})
            if ae < best[0]:
                best = (ae, {k: v.detach().clone() for k, v in model.state_dict().items()}, step)
            if say:
                say(f"    step {step}/{steps}: loss {float(loss.detach()):.4f}, validation AE {ae:.2f} mm "
                    f"({time.perf_counter() - t0:.0f} s)")
    if best[1] is not None:
        model.load_state_dict(best[1])
    model.eval()
    return {"history": hist, "best_step": best[2], "best_val_AE_mm": best[0], "seconds": time.perf_counter() - t0}


def save_surrogate(path: str | Path, variant: str, model, meta: dict | None = None) -> None:
    """A bank-trained DeepSim that ``deepsim.init_checkpoint`` starts a run from: the variant, its
    weights and what it was trained on (plain containers: it loads with weights_only=True)."""
    torch.save({"kind": "deepsim-surrogate", "variant": variant, "deepsim": model.state_dict(), "meta": meta or {}},
               path)


def gradient_moves(obj_trans: np.ndarray, grad: np.ndarray, step_m: float, seed: int = 0) -> dict[str, np.ndarray]:
    """Object translations (N, 3) moved by ``step_m`` down the surrogate's gradient of SD with respect to
    them (``grad``, (N, 3)), up it, and in a random direction (``seed``): the gradient check's moves."""
    unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    rnd = np.random.default_rng(seed).normal(size=unit.shape)
    rnd /= np.linalg.norm(rnd, axis=1, keepdims=True)
    return {"descent": obj_trans - step_m * unit, "ascent": obj_trans + step_m * unit, "random": obj_trans + step_m * rnd}


def summarise_moves(base_sd_m: np.ndarray, moved_sd_m: dict[str, np.ndarray],
                    threshold_m: float = STABLE_THRESHOLD_M) -> dict[str, dict]:
    """Per move: the fraction of inputs whose simulated SD dropped, the median change, the SR after."""
    out = {}
    for name, sd in moved_sd_m.items():
        ok = np.isfinite(sd) & np.isfinite(base_sd_m)
        d = sd[ok] - base_sd_m[ok]
        out[name] = {"n": int(ok.sum()), "lower_pct": 100 * float((d < 0).mean()),
                     "median_change_mm": 1e3 * float(np.median(d)), "SR_pct": 100 * float((sd[ok] < threshold_m).mean())}
    return out
