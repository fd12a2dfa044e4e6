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

from protocol import STATUS_OK

from .models import SD_CLAMP_M, SimTargets, approximation_error_m
from .nearfield import STABLE_THRESHOLD_M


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
    return {"n": int(ok.sum()), "AE_mm": 1e3 * approximation_error_m(p, s),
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


def save_surrogate(path: str | Path, variant: str, model, meta: dict | None = None, hand=None) -> None:
    """A bank-trained DeepSim that ``deepsim.init_checkpoint`` starts a run from: the variant, its
    weights and what it was trained on (plain containers: it loads with weights_only=True); with ``hand``
    (the hand model of its bank), that hand's mesh as its template, through which it reads any other mesh
    of a hand with the same parts (trainer/deepsim/hand_points.py)."""
    from .surrogates import HandTemplate

    d = {"kind": "deepsim-surrogate", "variant": variant, "deepsim": model.state_dict(), "meta": meta or {}}
    if hand is not None:
        d["hand_template"] = HandTemplate.of_hand(hand).to_checkpoint()
    torch.save(d, path)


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


# ------------------------------------------------------------------------------------------ the floor

JITTER_TRANS_M = 0.001  # the floor's small moves: N(0, 1 mm) per axis
JITTER_ROT_RAD = 0.01  # and N(0, 0.01 rad) per rotation axis


def jittered(cfg, gen: torch.Generator, what: str):
    """``cfg`` (a refinement Config) with the object (``what`` = "object") or the whole hand about its
    root ("hand") moved by N(0, JITTER_TRANS_M) per axis and turned by N(0, JITTER_ROT_RAD) per axis."""
    from ..hand.lbs import axis_angle_to_matrix
    from ..labels.configs import Config

    b = len(cfg)
    d_rot = axis_angle_to_matrix(torch.randn(b, 3, generator=gen) * JITTER_ROT_RAD)
    d_t = torch.randn(b, 3, generator=gen) * JITTER_TRANS_M
    if what == "object":
        return Config(cfg.rot, cfg.betas, cfg.trans, d_rot @ cfg.obj_rot, cfg.obj_trans + d_t, cfg.obj_index)
    rot = torch.cat([d_rot[:, None] @ cfg.rot[:, :1], cfg.rot[:, 1:]], 1)  # the global rotation turns about the root
    return Config(rot, cfg.betas, cfg.trans + d_t, cfg.obj_rot, cfg.obj_trans, cfg.obj_index)


def floor_figures(sd: np.ndarray, jit: np.ndarray, threshold_m: float) -> dict:
    """What the label's own noise scores: |SD - median of its jitters| (mm, SDs clamped at 0.2 m), the
    mean change a jitter makes, and the rate at which a jitter flips the stable side."""
    ok = np.isfinite(sd) & np.isfinite(jit).all(1)
    c, j = np.minimum(sd[ok], SD_CLAMP_M), np.minimum(jit[ok], SD_CLAMP_M)
    med = np.median(j, axis=1)
    return {"n": int(ok.sum()), "k": int(jit.shape[1]), "floor_mm": 1e3 * float(np.abs(c - med).mean()),
            "mean_abs_change_mm": 1e3 * float(np.abs(j - c[:, None]).mean()),
            "flip_pct": 100 * float(((j < threshold_m) != (c < threshold_m)[:, None]).mean())}


def measure_floor(labels, hand, table, rows, profile, jitters: int, seed: int = 0) -> dict:
    """:func:`floor_figures` of ``rows`` (BankRows with labels), each simulated again ``jitters`` times with
    the object jittered, through ``labels`` (a pool or label service)."""
    from ..labels.configs import submit_configs

    cfg, gen = rows.config(), torch.Generator().manual_seed(seed)
    moved = [jittered(cfg, gen, "object") for _ in range(jitters)]
    futures = [submit_configs(labels, m, table.assets(), hand.topology(), profile, f"floor{seed}-{k}", hand)
               for k, m in enumerate(moved)]
    jit = np.stack([[f.result().displacement_m if f.result().status == STATUS_OK else np.nan for f in fs]
                    for fs in futures], 1)
    return floor_figures(rows.sd_m, jit, profile.stable_threshold_m)


# ------------------------------------------------------------------------------------------ a bank to a surrogate

NOISY_GROUP = 1  # the bank's noisy inputs at the calibrated level: what a surrogate is scored on


def split_grasps(grasp: np.ndarray, heldout_fraction: float, seed: int = 0) -> tuple[np.ndarray, ...]:
    """(train, validation, held-out) row indices, split by grasp (no grasp in two parts): ``heldout_fraction``
    of the grasps held out, half as many for validation."""
    ids = np.unique(grasp)
    ids = ids[np.random.default_rng(seed).permutation(len(ids))]
    n_ho = max(1, int(round(heldout_fraction * len(ids))))
    n_val = max(1, n_ho // 2)
    if len(ids) < n_ho + n_val + 1:
        raise ValueError(f"a bank of {len(ids)} grasps cannot be split into training, validation and held-out grasps")
    part = np.zeros(int(grasp.max()) + 1, int)
    part[ids[:n_ho]], part[ids[n_ho:n_ho + n_val]] = 2, 1
    p = part[grasp]
    return np.flatnonzero(p == 0), np.flatnonzero(p == 1), np.flatnonzero(p == 2)


def fit_on_bank(folder: Path, variant: str = "point", steps: int = 2000, batch: int = 512, lr: float = 1e-3,
                seed: int = 0, heldout_fraction: float = 0.1, labels=None, floor_rows: int = 200,
                floor_jitters: int = 4, say=print):
    """A near-field surrogate fitted on the bank in ``folder`` (a ``trainer bank`` folder), scored on its
    held-out grasps' noisy inputs beside one constant and, given ``labels`` (a pool), the floor.
    Returns (model, card): the card is what :func:`save_surrogate` keeps beside the weights and what
    ``trainer.deepsim.surrogates.load_surrogate`` checks a hand against."""
    import mujoco

    import protocol

    from ..training.batches import ObjectTable
    from ..hand import load_hand
    from .nearfield import K_HAND, K_OBJ, NearFieldFeatures, make_surrogate
    from .bank import BankManifest, load_bank
    from .surrogates import topology_key

    m = BankManifest.load(folder)
    paths = m.chunk_files(folder)
    if not paths:
        raise FileNotFoundError(f"{folder}: no chunk of the bank yet (trainer bank makes them)")
    rows = load_bank(paths)
    rows = rows.subset(np.flatnonzero(rows.ok))
    hand = load_hand(m.hand, m.mano_dir)
    table = ObjectTable(m.objects, None, m.sdf_resolution)
    train, val, held = split_grasps(rows.grasp, heldout_fraction, seed)
    say(f"bank {folder}: {len(rows)} labels of {len(np.unique(rows.grasp))} grasps ({len(paths)} chunks); "
        f"{len(train)} training, {len(val)} validation, {len(held)} held-out rows")
    near = NearFieldFeatures(table.geometry, hand.faces, hand.n_verts)
    cache = Path(folder) / f"features-nearfield-{m.sdf_resolution}-{len(rows)}.pt"
    if cache.is_file():
        feats = torch.load(cache, weights_only=True)
    else:
        t0 = time.perf_counter()
        feats = bank_features(rows, hand, near)
        torch.save(feats, cache)
        say(f"features: {tuple(feats.shape)} in {time.perf_counter() - t0:.0f} s (kept in {cache.name})")
    sd = torch.tensor(rows.sd_m, dtype=torch.float32)
    val_n = val[rows.group[val] == NOISY_GROUP]
    held_n = held[rows.group[held] == NOISY_GROUP]
    model = make_surrogate(variant)
    hist = fit(model, feats[train], sd[train], steps, batch=batch, lr=lr, seed=seed,
               val=(feats[val_n], sd[val_n]), eval_every=max(1, steps // 8), say=say)
    threshold = protocol.get_profile(m.profile).stable_threshold_m
    ho_sd = rows.sd_m[held_n]
    card = {
        "variant": variant, "model_options": {}, "hand_model": m.hand, "hand_verts": hand.n_verts,
        "hand_topology": topology_key(hand.faces.numpy(), hand.parts.numpy()), "profile": m.profile,
        "profile_hash": protocol.get_profile(m.profile).hash, "simulator": f"mujoco {mujoco.__version__}",
        "sdf_resolution": m.sdf_resolution, "k_hand": K_HAND, "k_obj": K_OBJ, "objects": list(table.names),
        "bank": {"folder": str(folder), "grasps": int(len(np.unique(rows.grasp))), "labels": int(len(rows)),
                 "seed": m.seed, "spec": m.spec, "noise": m.noise},
        "fit": {"steps": steps, "batch": batch, "lr": lr, "seed": seed, **{k: v for k, v in hist.items() if k != "history"}},
        "heldout_grasps": int(len(np.unique(rows.grasp[held]))),
        "heldout": scores(predict(model, feats[held_n]), ho_sd, threshold),
        "heldout_class_head": class_scores(predict_logit(model, feats[held_n]), ho_sd, threshold),
        "constant": constant_scores(rows.sd_m[train][rows.group[train] == NOISY_GROUP], ho_sd),
        "floor": None,
    }
    if labels is not None and floor_rows > 0:
        pick = held_n[np.random.default_rng(seed).permutation(len(held_n))[:floor_rows]]
        card["floor"] = measure_floor(labels, hand, table, rows.subset(pick), protocol.get_profile(m.profile),
                                      floor_jitters, seed)
    return model, card


def card_lines(card: dict) -> list[str]:
    """The fit's figures as the command prints them: the surrogate beside a constant and the floor."""
    h, k, c, f = card["heldout"], card["heldout_class_head"], card["constant"], card["floor"]
    floor = (f"{f['floor_mm']:.2f} mm (|SD - median of {f['k']} jitters|, {f['n']} inputs; a jitter flips the "
             f"stable side {f['flip_pct']:.1f}% of the time)") if f else "not measured (no pool given)"
    return [f"held-out: {h['n']} noisy inputs of {card['heldout_grasps']} grasps, {h['stable_pct']:.1f}% stable",
            f"  per-sample AE {h['AE_mm']:.2f} mm (constant {c['AE_mm']:.2f}; floor {floor})",
            f"  aggregate AE {h['AE_aggregate_mm']:.2f} mm (constant {c['AE_aggregate_mm']:.2f})",
            f"  SD head: balanced accuracy {h['balanced_acc_pct']:.1f}%, AUC {h['auc']:.3f} (constant 50%, 0.5)",
            f"  class head: balanced accuracy {k['balanced_acc_pct']:.1f}%, AUC {k['auc']:.3f}"]


def card_markdown(card: dict, name: str) -> str:
    """The card for a reader, beside the checkpoint."""
    b = card["bank"]
    return "\n".join([
        f"# Surrogate `{name}`: `{card['variant']}` near-field network", "",
        f"- For the {card['hand_model']} hand ({card['hand_verts']} vertices, topology `{card['hand_topology'][:16]}`), "
        f"labels of `{card['profile']}` (hash `{card['profile_hash']}`, {card['simulator']}).",
        f"- Trained on the bank `{b['folder']}`: {b['labels']:,} labels of {b['grasps']:,} grasps (seed {b['seed']}), "
        f"objects {', '.join(card['objects'])}; SDF grids at {card['sdf_resolution']}^3.",
        f"- Fit: {card['fit']['steps']} AdamW steps of {card['fit']['batch']} (lr {card['fit']['lr']:g}), best "
        f"validation AE {card['fit']['best_val_AE_mm']:.2f} mm at step {card['fit']['best_step']}.", "",
        "## How well it predicts the simulator", "", *card_lines(card), ""])
