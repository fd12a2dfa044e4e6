"""``trainer evaluate``: the paper's table for a checkpoint on a data set, or for a predictions file."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from protocol import HandTopology, get_profile

from . import evaluate as ev
from .batches import ObjectTable
from .models.base import default_threads


class _FeatureContext:
    """What DeepSim's features need: the object table, the hand faces and their adjacency."""

    def __init__(self, table: ObjectTable, hand):
        from .geometry import vertex_faces
        from .models.deepsim import deepsim_features

        self.table = table
        self._f = lambda v, r, rot, t, i: deepsim_features(v, r, rot, t, i, table.geometry, hand.faces,
                                                           vertex_faces(hand.faces, hand.n_verts))

    def features(self, *a):
        return self._f(*a)


def load_checkpoint_models(path: Path):
    from .config import checkpoint_config
    from .models.base import BaseNet
    from .models.deepsim import feature_dim, make_deepsim
    from .train import load_hand_model

    d = torch.load(path, weights_only=False, map_location="cpu")
    cfg = checkpoint_config(d)
    hand = load_hand_model(cfg)
    net = BaseNet(hand, cfg.model.backbone, cfg.model.image_size, d["depth_radius_m"], cfg.model.deconv_channels,
                  skips=cfg.model.skips)
    net.load_state_dict(d["net"])
    deepsim = None
    if cfg.train.use_deepsim:
        deepsim = make_deepsim(cfg.deepsim.variant, feature_dim(hand.n_verts), cfg.deepsim.hidden)
        deepsim.load_state_dict(d["deepsim"])
        deepsim.eval()
    return cfg, hand, net.eval(), deepsim


def evaluate_checkpoint(checkpoint: Path, pool, data: str | None = None, split: str | None = None,
                        save_predictions: str | None = None) -> tuple[dict, dict]:
    """(metrics, predictions) of a checkpoint on a split, simulated through ``pool``."""
    from .train import load_split

    cfg, hand, net, deepsim = load_checkpoint_models(checkpoint)
    if data:
        cfg.data.root = data
    samples = load_split(cfg, split or cfg.data.test_split, cfg.data.max_test_samples)
    table = ObjectTable(sorted({s.obj_name for s in samples}), cfg.data.ycb_root, cfg.deepsim.sdf_resolution)
    default_threads()  # predictions first, on every core; the workers simulate afterwards
    pred = ev.predict(net, samples, table, cfg.model.image_size)
    topology = hand.topology()
    profile = get_profile(cfg.pool.profile)
    pool.add_asset(topology)
    for m in table.models:
        pool.add_asset(m.as_asset())
    results = ev.simulate(pool, pred, topology, table, profile)
    metrics = {**ev.accuracy_metrics(pred, table), **ev.physics(results)}
    metrics["AE_mm"] = ev.deepsim_error(deepsim, _FeatureContext(table, hand), pred, results)
    pred["sim_displacement_m"] = np.array([r.displacement_m for r in results])
    if save_predictions:
        np.savez(save_predictions, **pred, hand_faces=hand.faces.numpy(), hand_parts=hand.parts.numpy())
    return metrics, pred


def evaluate_predictions(path: str, pool, profile_name: str = "deepsimho-v1") -> dict:
    with np.load(path, allow_pickle=False) as d:
        pred = {k: d[k] for k in d.files}
    for k in ("hand_verts", "hand_faces", "hand_parts", "obj_name", "obj_rot", "obj_trans"):
        if k not in pred:
            raise ValueError(f"{path}: missing array {k!r}")
    table = ObjectTable(sorted({str(n) for n in pred["obj_name"]}))
    topology = HandTopology(pred["hand_faces"], pred["hand_parts"])
    pool.add_asset(topology)
    for m in table.models:
        pool.add_asset(m.as_asset())
    results = ev.simulate(pool, pred, topology, table, get_profile(profile_name))
    return {**(ev.accuracy_metrics(pred, table) if "joints3d" in pred else {}), **ev.physics(results)}


def evaluate_command(args, CliError) -> int:
    from .cli import _check_transport, _pool_options
    from .pool import SimPool

    _check_transport(args)
    with SimPool(_pool_options(args)) as pool:
        try:
            if args.checkpoint:
                metrics, _ = evaluate_checkpoint(Path(args.checkpoint), pool, args.data, args.split,
                                                 args.save_predictions)
                name = args.name or Path(args.checkpoint).parent.name
                out = args.json or str(Path(args.checkpoint).with_name("metrics.json"))
            else:
                metrics = evaluate_predictions(args.predictions, pool)
                name = args.name or Path(args.predictions).stem
                out = args.json
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise CliError(str(exc)) from None
    print(ev.format_table({name: metrics}))
    if out:
        ev.write_json(out, {name: metrics})
        print(f"wrote {out}", file=sys.stderr)
    return 0
