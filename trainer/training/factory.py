"""Building a run: the one place that turns a configuration into data, a hand model, networks,
optimisers, a label source and a simulation pool. ``trainer train``, ``trainer evaluate``, the demo and
the benchmarks all build through here, so they cannot disagree about how a run is made.

- :func:`build_run` -> :class:`Run`: everything :mod:`trainer.training.algorithm` trains, from a configuration.
- :func:`open_pool` and :func:`attach_labels`: the simulation pool from ``[pool]``, and the run's assets
  registered with it behind the label cache.
- :func:`load_trained`: the networks of a checkpoint, for evaluation and analysis.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from protocol import SimProfile, get_profile

from .batches import Batch, Batcher, ObjectTable
from .checkpoint_io import load_checkpoint_file, save_checkpoint_file
from .config import REAL_DATA_KINDS, ConfigError, PoolSection, TrainConfig, checkpoint_config
from ..data import open_dataset
from .loader import BatchStream
from ..models.base import BaseNet
from ..deepsim import nearfield as surrogate
from ..deepsim.models import DeepSimBase, DeepSimFeatures, ObjectGeometry, ReplayBuffer

log = logging.getLogger("trainer.training.factory")


def load_samples(cfg: TrainConfig, split: str, limit: int | None = None) -> list:
    """The samples of a split of the configured data set, in memory (at most ``limit``)."""
    ds = open_dataset(cfg.data, split)
    n = len(ds) if limit is None else min(limit, len(ds))
    return [ds[i] for i in range(n)]


def load_hand_model(cfg: TrainConfig):
    from ..hand import load_hand

    return load_hand(cfg.model.hand, cfg.data.mano_dir)


def object_table(cfg: TrainConfig, samples) -> ObjectTable:
    """The objects that ``samples`` hold, with their geometry for DeepSim and the losses."""
    return ObjectTable(sorted({s.obj_name for s in samples}), cfg.data.ycb_root, cfg.deepsim.sdf_resolution)


def depth_radius(samples) -> float:
    """R of the 2.5D heatmaps: |z - z_root| over joints and object centres of the training data
    (99th percentile, with a 20% margin)."""
    rel = [np.abs(np.concatenate([s.joints3d[:, 2], [s.obj_trans[2]]]) - s.joints3d[0, 2]).max() for s in samples]
    return float(np.percentile(rel, 99) * 1.2)


def build_base_net(cfg: TrainConfig, hand, depth_radius_m: float, imagenet: bool = True) -> BaseNet:
    """The base network; ``imagenet``: start its encoder from local ImageNet weights when there are any
    (off when a checkpoint's weights replace them anyway)."""
    m = cfg.model
    return BaseNet(hand, m.backbone, m.image_size, depth_radius_m, m.deconv_channels,
                   m.weights_dir if imagenet else None, skips=m.skips)


def build_deepsim(cfg: TrainConfig, hand) -> DeepSimBase:
    return surrogate.build_deepsim(cfg.deepsim.variant, hand.n_verts, cfg.deepsim.hidden)


@dataclass(eq=False)
class Run:
    """The pieces of one training run. ``labels`` (a ``CachedLabeller``) is None until a pool is
    attached, and stays None for a run that never simulates (the baseline). ``cfg`` is the resolved
    configuration: stages given in epochs are in steps here too."""

    cfg: TrainConfig
    out: Path
    samples: list
    hand: object  # trainer.hand.HandModel
    table: ObjectTable
    features: DeepSimFeatures
    net: BaseNet
    deepsim: DeepSimBase
    opt_base: torch.optim.Optimizer
    opt_sim: torch.optim.Optimizer
    replay: ReplayBuffer | None
    batcher: Batcher
    profile: SimProfile
    topology: object  # protocol.HandTopology
    device: torch.device = torch.device("cpu")
    stream: BatchStream | None = None
    labels: object | None = None

    @property
    def total_steps(self) -> int:
        t = self.cfg.train
        return t.base_steps + t.warmup_steps + t.joint_steps

    @property
    def simulates(self) -> bool:
        """Whether any step needs simulator labels (DeepSim on, and a warm-up or joint stage)."""
        t = self.cfg.train
        return t.use_deepsim and (t.warmup_steps + t.joint_steps) > 0

    @property
    def amp(self) -> bool:
        return self.cfg.train.amp and self.device.type == "cuda"

    def batch(self, step: int) -> Batch:
        """The training batch of ``step``, on the run's device."""
        if self.stream is None:
            return self.batcher.batch(step).to(self.device)
        return self.stream(step)

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()


def check_startable(cfg: TrainConfig) -> None:
    """A configuration on a real data set trains DeepSim against a trained base network: one from
    ``model.init_checkpoint`` or one trained first for ``train.base_epochs`` (or ``base_steps``)."""
    t = cfg.train
    if cfg.data.kind in REAL_DATA_KINDS and not cfg.model.init_checkpoint and not t.base_epochs and not t.base_steps:
        raise ConfigError(f"{cfg.name}: DeepSim is trained against a trained base network: set "
                          f"model.init_checkpoint=FILE (a trainer checkpoint), or train.base_epochs=N to train one first")


def load_init_checkpoint(path: str) -> dict:
    """The base network's weights and depth radius from ``model.init_checkpoint``."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"model.init_checkpoint: no file {p}")
    d = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(d, dict) or "net" not in d or "depth_radius_m" not in d:
        raise ConfigError(f"model.init_checkpoint {p}: not a checkpoint of trainer train (it needs 'net' and "
                         f"'depth_radius_m'; docs/training.md says how to convert other weights)")
    return d


def load_net_weights(net: BaseNet, state: dict, source: str) -> None:
    """``net.load_state_dict(state)``, or a one-line ConfigError (a ValueError) saying what does not fit."""
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    extra = [k for k in state if k not in own]
    shapes = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or extra or shapes:
        parts = [f"{len(v)} {what} (e.g. {v[0]})" for what, v in
                 (("missing keys", missing), ("unexpected keys", extra), ("shape mismatches", shapes)) if v]
        raise ConfigError(f"{source}: its network does not fit this configuration's model: {'; '.join(parts)}")
    net.load_state_dict(state)


def build_run(cfg: TrainConfig) -> Run:
    """Everything a run trains, from its configuration, on ``train.device``; the networks initialised
    from ``train.seed`` (the base network from ``model.init_checkpoint`` when one is given)."""
    from .device import resolve_device

    check_startable(cfg)
    device = resolve_device(cfg.train.device)
    torch.manual_seed(cfg.train.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    samples = load_samples(cfg, cfg.data.train_split, cfg.data.max_train_samples)
    hand = load_hand_model(cfg)
    table = object_table(cfg, samples)
    t = cfg.train
    batcher = Batcher(samples, table, t.batch_size, cfg.model.image_size, t.seed, t.jitter)
    cfg = dataclasses.replace(cfg, train=t.with_epochs(batcher.per_epoch))
    t = cfg.train
    init = load_init_checkpoint(cfg.model.init_checkpoint) if cfg.model.init_checkpoint else None
    net = build_base_net(cfg, hand, init["depth_radius_m"] if init else depth_radius(samples), imagenet=init is None)
    if init:
        load_net_weights(net, init["net"], f"model.init_checkpoint {cfg.model.init_checkpoint}")
    deepsim = build_deepsim(cfg, hand)
    if cfg.deepsim.init_checkpoint:
        surrogate.load_deepsim_weights(deepsim, cfg.deepsim.init_checkpoint, cfg.deepsim.variant)
    net.to(device)  # the hand model is the network's module: its buffers move with it
    deepsim.to(device)
    table.to(device)
    features = surrogate.deepsim_features(cfg.deepsim.variant, table.geometry, hand.faces, hand.n_verts)
    stream = BatchStream(batcher, device, cfg.data.num_workers, end=t.base_steps + t.warmup_steps + t.joint_steps)
    return Run(cfg=cfg, out=out, samples=samples, hand=hand, table=table, features=features, net=net,
               deepsim=deepsim, opt_base=torch.optim.Adam(net.parameters(), lr=t.lr),
               opt_sim=torch.optim.Adam(deepsim.parameters(), lr=cfg.deepsim.lr),
               replay=ReplayBuffer(cfg.deepsim.replay_capacity) if cfg.deepsim.replay_capacity > 0 else None,
               batcher=batcher, profile=get_profile(cfg.pool.profile), topology=hand.topology(), device=device,
               stream=stream)


def open_pool(pool: PoolSection, **options):
    """A SimPool from the ``[pool]`` section (local workers, or a router to connect to); ``options``
    override further ``PoolOptions`` fields."""
    from ..labels.pool import PoolOptions, SimPool

    return SimPool(PoolOptions(namespace=pool.namespace, connect=list(pool.connect), zenoh_config=pool.zenoh_config,
                               local_workers=0 if pool.connect else pool.local_workers,
                               **{"audit_fraction": pool.audit_fraction, **options}))


def attach_labels(pool, topology, table: ObjectTable, label_cache: str | None):
    """Serve the hand topology and the table's objects through ``pool`` and return a label source that
    answers repeated configurations from the label cache (``label_cache``: a SQLite path, or None)."""
    from ..labels.cache import CachedLabeller, LabelCache

    labels = CachedLabeller(pool, LabelCache(label_cache) if label_cache else None)
    labels.add_assets(topology, *table.assets())
    return labels


def load_ik_weights(run: Run, say=log.info) -> None:
    """The IK network is pretrained once per (hand model, IK architecture, steps) on this machine and
    kept in the cache directory (``$DEEPSIMHO_CACHE_DIR/ik``, beside the CoACD decompositions): it
    depends on nothing else, and pretraining costs minutes on a CPU."""
    from simworker.decompose import default_cache_dir

    from ..models.ik import pretrain_ik

    ik, steps = run.net.ik, run.cfg.model.ik_steps
    shapes = ",".join(f"{k}:{tuple(v.shape)}" for k, v in ik.state_dict().items())
    arch = hashlib.sha256(shapes.encode()).hexdigest()[:8]
    path = default_cache_dir() / "ik" / f"ik-{run.hand.name}-{run.topology.hash[:12]}-{arch}-{steps}.pt"
    if path.is_file():
        ik.load_state_dict(torch.load(path, weights_only=True))
        return
    say(f"pretraining the IK network on random poses of the {run.hand.name} hand ({steps} steps)")
    trained = pretrain_ik(copy.deepcopy(run.hand).cpu(), steps=steps, seed=0, log=lambda s, e: say(f"  ik step {s}: joint error "
                                                                             f"{1e3 * e:.1f} mm"))
    ik.load_state_dict(trained.state_dict())
    save_checkpoint_file(trained.state_dict(), path)


@dataclass(eq=False)
class TrainedNets:
    """A checkpoint's networks in eval mode (``deepsim`` None for a run without DeepSim)."""

    cfg: TrainConfig
    hand: object
    net: BaseNet
    deepsim: DeepSimBase | None
    checkpoint: dict

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def features(self, table: ObjectTable) -> DeepSimFeatures:
        """DeepSim's features for ``table``'s objects, on the networks' device."""
        geometry = [ObjectGeometry(g.name, g.points.to(self.device), g.sdf.to(self.device)) for g in table.geometry]
        return surrogate.deepsim_features(self.cfg.deepsim.variant, geometry, self.hand.faces, self.hand.n_verts)


def load_trained(path: str | Path, device: str | torch.device = "cpu") -> TrainedNets:
    """The configuration and networks of a checkpoint written by ``trainer train``, on ``device`` (a
    ``train.device`` value or a torch device), whatever device it was trained on."""
    from .device import resolve_device

    d = read_checkpoint(path)
    cfg = checkpoint_config(d)
    device = resolve_device(device) if isinstance(device, str) else device
    hand = load_hand_model(cfg)
    net = build_base_net(cfg, hand, d["depth_radius_m"], imagenet=False)
    load_net_weights(net, d["net"], f"checkpoint {path}")
    deepsim = None
    if cfg.train.use_deepsim:
        deepsim = build_deepsim(cfg, hand)
        deepsim.load_state_dict(d["deepsim"])
        deepsim.to(device).eval()
    return TrainedNets(cfg, hand, net.to(device).eval(), deepsim, d)


def read_checkpoint(path: str | Path) -> dict:
    """A checkpoint's contents on the CPU (tensors saved on any device are mapped there), read with
    ``weights_only=True``: a file that needs more raises an UnsafeCheckpointError (a ConfigError) naming
    it, unless DEEPSIMHO_UNSAFE_CHECKPOINTS=1 allows it (:mod:`trainer.training.checkpoint_io`)."""
    return load_checkpoint_file(path, map_location="cpu")
