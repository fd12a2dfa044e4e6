"""Training configuration: one dataclass with defaults that run, named configurations, overrides.

``trainer train --config synthetic-cpu train.joint_steps=200 deepsim.variant=mlp_t`` loads a named
configuration (or a JSON/YAML file) and applies ``section.key=value`` overrides (values parsed as
JSON when possible: numbers, true/false, lists).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class DataConfig:
    kind: str = "synthetic"  # synthetic | dexycb | ho3d
    root: str = "out/synth"
    train_split: str = "train"
    test_split: str = "test"
    mano_dir: str | None = None  # MANO_RIGHT.pkl folder (real data sets)
    ycb_root: str | None = None  # YCB models for DexYCB/HO3D objects (default: procedural look-alikes)
    max_train_samples: int | None = None
    max_test_samples: int | None = None


@dataclass
class ModelConfig:
    hand: str = "procedural"  # procedural | mano
    backbone: str = "resnet18"
    image_size: int = 128
    deconv_channels: int = 128
    # Lateral connections from the encoder's stages into the deconvolutions (BaseNet); False is the
    # paper's plain deconvolution head. On: trained from scratch, keypoints are localised sooner.
    skips: bool = True
    weights_dir: str | None = None  # ImageNet weights, only if present locally
    ik_steps: int = 3000


@dataclass
class DeepSimConfig:
    variant: str = "mlp_s"  # mlp_s | mlp_t | mlp_rt | lstm_t
    hidden: list[int] = field(default_factory=lambda: [1024, 1024, 1024, 512, 256, 128])
    lr: float = 1e-4
    sdf_resolution: int = 48
    # Replay (not in the paper, which updates DeepSim once on each fresh batch): keep the last
    # replay_capacity labelled configurations and take replay_updates extra steps of replay_batch rows
    # from them per batch, so each simulated label is learnt from more than once. 0 disables it.
    replay_capacity: int = 4096
    replay_updates: int = 4
    replay_batch: int = 64


@dataclass
class TrainSection:
    seed: int = 0
    batch_size: int = 16
    lr: float = 1e-3  # base network while training from scratch on synthetic data
    # The refinement stages: the paper's 5e-5. From a briefly trained base network on a CPU budget,
    # accuracy gradients are still ~10x larger than DeepSim's, so the synthetic CPU configuration uses
    # lambda_s 10 with the object-only gradient. Measured by benchmarks/stability_gain.py (docs/
    # stability_gain.md): at 2e-4 the predictions drift more under the accuracy losses alone than the
    # stability loss moves them, and one seed's gain did not reproduce with another; at 5e-5 SD fell
    # with both refinement seeds.
    joint_lr: float = 5e-5
    base_steps: int = 1500  # stage 0: accuracy losses only, whole network (the paper starts pretrained)
    warmup_steps: int = 300  # stage 1: DeepSim alone, on labelled predictions/perturbed/ground truth
    joint_steps: int = 600  # stage 2: Algorithm 1
    use_deepsim: bool = True  # False: the "w/o DeepSim" baseline (same stages, no stability loss)
    stability_grad: str = "deepsim"  # deepsim | finite_difference (ablation: MuJoCo's mjd_transitionFD)
    freeze_encoder_in_joint: bool = True
    lambda_h: float = 0.5
    lambda_o1: float = 0.0
    lambda_o2: float = 0.2
    lambda_d: float = 0.1
    lambda_s: float = 10.0
    # Not in the paper: use the stability loss only while DeepSim's error on new predictions (measured
    # before it learns them, averaged with weight stability_gate_ema per batch) is under this many mm.
    # When the base network moves its predictions where DeepSim is wrong, the loss pauses until
    # DeepSim has caught up, instead of following a gradient that no longer describes the simulator.
    # 0 disables the gate (the paper's configurations).
    stability_gate_ae_mm: float = 10.0
    stability_gate_ema: float = 0.2
    # Where the stability loss's gradient goes: hand_and_object (the paper, and its configurations) or
    # object (the hand mesh and root are held). The synthetic CPU configuration uses object: a briefly
    # trained DeepSim's hand gradient is no better than chance (benchmarks/deepsim_gradient.py).
    stability_grad_to: str = "object"
    # Not in the paper: in the joint stage (both arms), where the ground truth is stable, keep the
    # predicted object touching the hand: lambda_contact * relu(gap + contact_margin_m), gap being the
    # nearest hand vertex's signed distance to the object (> 0: the hand does not touch it, and an
    # object the hand does not touch falls). Its gradient goes where stability_grad_to says. 0 disables
    # it (the default: 100 with a 5 mm margin, on from the first joint step or half way, kept more objects
    # in the hand and lowered SD, and raised SR less than without it, docs/stability_gain.md).
    lambda_contact: float = 0.0
    contact_margin_m: float = 0.005
    lambda_uvd: float = 1.0
    lambda_heatmap: float = 1.0
    perturb_trans_std_m: float = 0.05
    perturb_rot_deg: float = 180.0  # the random rotation of the perturbed group (180: uniform)
    jitter: float = 0.1
    lookahead: int = 1  # batches whose labels are requested ahead of use
    grad_clip: float = 1.0
    log_every: int = 25
    checkpoint_every: int = 200
    eval_every: int = 0  # 0: only at the end


@dataclass
class PoolSection:
    local_workers: int = 2
    connect: list[str] = field(default_factory=list)
    namespace: str = "default"
    zenoh_config: str | None = None
    profile: str = "deepsimho-v1"
    label_cache: str = "out/labels.sqlite"


@dataclass
class TrainConfig:
    name: str = "synthetic-cpu"
    out_dir: str = "out/run"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    deepsim: DeepSimConfig = field(default_factory=DeepSimConfig)
    train: TrainSection = field(default_factory=TrainSection)
    pool: PoolSection = field(default_factory=PoolSection)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        sections = {f.name: f.type for f in dataclasses.fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in sections:
                raise ValueError(f"unknown config section or key {k!r}")
            sub = {"data": DataConfig, "model": ModelConfig, "deepsim": DeepSimConfig, "train": TrainSection,
                   "pool": PoolSection}.get(k)
            if sub is None:
                kw[k] = v
            else:
                names = {f.name for f in dataclasses.fields(sub)}
                unknown = set(v) - names
                if unknown:
                    raise ValueError(f"unknown keys in [{k}]: {', '.join(sorted(unknown))}")
                kw[k] = sub(**v)
        return cls(**kw)


def checkpoint_config(checkpoint: dict) -> TrainConfig:
    """The configuration a checkpoint was trained with. Keys added since it was written take the value
    that reproduces it rather than today's default (``model.skips``: the plain deconvolution head)."""
    saved = checkpoint["config"]
    return TrainConfig.from_dict({**saved, "model": {"skips": False, **saved.get("model", {})}})


def _paper(kind: str, test_split: str, lambda_o1: float, lambda_o2: float) -> TrainConfig:
    """The paper's setting on a real data set: ResNet-34, 224 crops, batch 128, Adam 5e-5, MANO,
    lambda_h 0.5, lambda_d 0.1, lambda_s 0.1; the object loss per data set; workers behind a router;
    Algorithm 1 as published (no DeepSim replay, no gate on the stability loss, its gradient to the hand
    and the object)."""
    return TrainConfig(
        name=kind, out_dir=f"out/{kind}",
        data=DataConfig(kind=kind, root=f"data/{kind}", test_split=test_split, mano_dir="models/mano"),
        model=ModelConfig(hand="mano", backbone="resnet34", image_size=224, deconv_channels=256,
                          skips=False),
        train=TrainSection(batch_size=128, lr=5e-5, joint_lr=5e-5, base_steps=0, lambda_o1=lambda_o1,
                           lambda_o2=lambda_o2, lambda_s=0.1, stability_gate_ae_mm=0.0,
                           stability_grad_to="hand_and_object"),
        deepsim=DeepSimConfig(replay_capacity=0),
        pool=PoolSection(local_workers=0, connect=["tcp/localhost:7447"]),
    )


def _named() -> dict[str, TrainConfig]:
    configs = [TrainConfig(), _paper("dexycb", "test", 0.0, 0.2), _paper("ho3d", "v2-", 0.2, 0.0)]
    return {c.name: c for c in configs}


NAMED = _named()


def _parse_value(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    d = cfg.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not section.key=value")
        key, value = item.split("=", 1)
        parts = key.split(".")
        target = d
        for p in parts[:-1]:
            if p not in target or not isinstance(target[p], dict):
                raise ValueError(f"unknown config section {p!r} in {key!r}")
            target = target[p]
        if parts[-1] not in target:
            raise ValueError(f"unknown config key {key!r}")
        target[parts[-1]] = _parse_value(value)
    return TrainConfig.from_dict(d)


def load_config(name_or_path: str, overrides: list[str] = ()) -> TrainConfig:
    if name_or_path in NAMED:
        cfg = NAMED[name_or_path]
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(f"no configuration {name_or_path!r}: not one of {', '.join(NAMED)} nor a file")
        text = path.read_text()
        if path.suffix in (".yml", ".yaml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
        cfg = TrainConfig.from_dict(data)
    return apply_overrides(cfg, list(overrides))
