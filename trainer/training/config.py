"""Training configuration: typed dataclasses with defaults that run, named configurations, overrides.

``trainer train --config synthetic-cpu train.joint_steps=200 deepsim.variant=mlp_t`` loads a named
configuration (or a JSON/YAML file) and applies ``section.key=value`` overrides. Every value, from a file
or an override, is checked against its field's type at the door (:func:`check_value`), and a value that
does not fit is a :class:`ConfigError` naming the key, the value and the type expected:

- ``bool``: ``true`` or ``false`` in any case, nothing else (not ``0``, ``yes`` or ``False2``);
- ``int`` and ``float``: the text must parse as a number of that kind (a float must be finite);
- ``list[...]``: a JSON/YAML list (``[1024,512]``) or comma-separated items (``tcp/a:7447,tcp/b:7447``);
  each item is checked against the list's item type; a single item makes a list of one;
- ``X | None``: ``null`` or ``none`` (any case) for None;
- a ``Literal[...]``: one of its values.

A small checker of our own rather than OmegaConf's structured configs: OmegaConf also takes ``yes``,
``on`` and ``1`` for a boolean, and its errors are several lines long; here each rule is a few lines
and every error is one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..labels.audit import DEFAULT_FRACTION as DEFAULT_AUDIT_FRACTION


class ConfigError(ValueError):
    """A configuration value, key or file that cannot be used; the message is one line."""


REAL_DATA_KINDS = ("dexycb", "ho3d")  # data sets whose objects are the real YCB models


@dataclass
class DataConfig:
    kind: Literal["synthetic", "dexycb", "ho3d"] = "synthetic"
    root: str = "out/synth"
    train_split: str = "train"
    test_split: str = "test"
    mano_dir: str | None = None  # MANO_RIGHT.pkl folder (real data sets)
    ycb_root: str | None = None  # YCB models for DexYCB/HO3D objects (default: procedural look-alikes)
    max_train_samples: int | None = None
    max_test_samples: int | None = None
    # Processes that decode and crop the images of the coming batches (a torch DataLoader, prefetching
    # 2 batches each) while the trainer works; 0 decodes in the training process (the same batches).
    num_workers: int = 0

    def __post_init__(self):
        if self.num_workers < 0:
            raise ConfigError(f"config key data.num_workers: {self.num_workers} is not a count (>= 0)")


@dataclass
class ModelConfig:
    hand: Literal["procedural", "mano"] = "procedural"
    backbone: str = "resnet18"
    image_size: int = 128
    deconv_channels: int = 128
    # Lateral connections from the encoder's stages into the deconvolutions (BaseNet); False is the
    # paper's plain deconvolution head. Trained from scratch, keypoints are localised sooner with them.
    skips: bool = True
    # ImageNet weights for the encoder, found under their torchvision file name in weights_dir or in
    # torchvision's cache ($TORCH_HOME/hub/checkpoints, default ~/.cache/torch/hub/checkpoints); never downloaded.
    weights_dir: str | None = None
    # A base network trained elsewhere: a checkpoint of trainer train (its network is taken, not its
    # optimiser or step). The paper's configurations start from one, as the paper starts from ArtiBoost's.
    init_checkpoint: str | None = None
    ik_steps: int = 3000


@dataclass
class DeepSimConfig:
    # models.deepsim.VARIANTS (the paper's) and models.surrogate.NEAR_FIELD_VARIANTS (a test keeps them equal)
    variant: Literal["mlp_s", "mlp_t", "mlp_rt", "lstm_t", "point", "summary"] = "mlp_s"
    # A DeepSim trained elsewhere (a bank-trained surrogate of benchmarks/deepsim_learning.py, or a trainer
    # checkpoint) to start from: its weights, not its optimiser. The variant must match.
    init_checkpoint: str | None = None
    hidden: list[int] = field(default_factory=lambda: [1024, 1024, 1024, 512, 256, 128])
    lr: float = 1e-4
    sdf_resolution: int = 48
    # Replay (not in the paper, which updates DeepSim once on each fresh batch): keep the last
    # replay_capacity labelled configurations and take replay_updates extra steps of replay_batch rows
    # from them per batch, so each simulated label is learnt from more than once. 0 disables it.
    replay_capacity: int = 4096
    replay_updates: int = 4
    replay_batch: int = 64


DEVICE_PATTERN = re.compile(r"auto|cpu|mps|cuda(:\d+)?")


def check_device(spec: str) -> str:
    """``spec`` if it is a device ``train.device`` accepts, else a :class:`ConfigError`."""
    if not isinstance(spec, str) or not DEVICE_PATTERN.fullmatch(spec):
        raise ConfigError(f"config key train.device: {spec!r} is not one of auto, cpu, cuda, cuda:N, mps")
    return spec


@dataclass
class TrainSection:
    seed: int = 0
    # auto (CUDA if torch sees one, else MPS, else the CPU), cpu, cuda, cuda:N or mps
    device: str = "auto"
    amp: bool = False  # bf16 autocast of the base network's convolutions on CUDA (DeepSim stays fp32)
    batch_size: int = 16
    lr: float = 1e-3  # the base stage, training the base network from scratch on synthetic data
    # The warm-up and joint stages: the paper's 5e-5 (docs/training.md says why the CPU configuration keeps it).
    joint_lr: float = 5e-5
    base_steps: int = 1500  # stage 0: accuracy losses only, whole network (the paper starts pretrained)
    warmup_steps: int = 300  # stage 1: DeepSim alone, on labelled predictions/perturbed/ground truth
    joint_steps: int = 600  # stage 2: Algorithm 1
    # The same stages in epochs of the training set (the paper's schedule); when set, the stage lasts
    # ceil(epochs * samples // batch_size) steps and its *_steps value is ignored.
    base_epochs: float | None = None
    warmup_epochs: float | None = None
    joint_epochs: float | None = None
    use_deepsim: bool = True  # False: the "w/o DeepSim" baseline (same stages, no stability loss)
    # deepsim, or the ablation finite_difference (MuJoCo's mjd_transitionFD through the simulator)
    stability_grad: Literal["deepsim", "finite_difference"] = "deepsim"
    freeze_encoder_in_joint: bool = True
    lambda_h: float = 0.5
    lambda_o1: float = 0.0
    lambda_o2: float = 0.2
    lambda_d: float = 0.1
    lambda_s: float = 10.0
    # Not in the paper: use the stability loss only while DeepSim's error on new predictions (measured
    # before it learns them, averaged with weight stability_gate_ema per batch) is under this many mm,
    # so the base network never follows a gradient that no longer describes the simulator. 0 disables
    # the gate (the paper's configurations).
    stability_gate_ae_mm: float = 10.0
    stability_gate_ema: float = 0.2
    # Where the stability loss's gradient goes: hand_and_object (the paper, and its configurations) or
    # object (the hand mesh and root are held; docs/training.md says why the CPU configuration does).
    stability_grad_to: Literal["hand_and_object", "object"] = "object"
    # Not in the paper: in the joint stage (both arms), where the ground truth is stable, keep the
    # predicted object touching the hand: lambda_contact * relu(gap + contact_margin_m), gap being the
    # nearest hand vertex's signed distance to the object. Its gradient goes where stability_grad_to
    # says. 0 disables it (the default; docs/training.md has what it did).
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

    def __post_init__(self):
        check_device(self.device)
        for k in ("base_epochs", "warmup_epochs", "joint_epochs"):
            v = getattr(self, k)
            if v is not None and v < 0:
                raise ConfigError(f"config key train.{k}: {v!r} is negative")

    def with_epochs(self, steps_per_epoch: int) -> "TrainSection":
        """This section with every stage given in epochs turned into steps (``steps_per_epoch`` batches
        make an epoch)."""
        kw = {f"{k}_steps": math.ceil(getattr(self, f"{k}_epochs") * steps_per_epoch)
              for k in ("base", "warmup", "joint") if getattr(self, f"{k}_epochs") is not None}
        return dataclasses.replace(self, **kw)


@dataclass
class PoolSection:
    local_workers: int = 2
    connect: list[str] = field(default_factory=list)
    namespace: str = "default"
    zenoh_config: str | None = None
    profile: str = "deepsimho-v1"
    label_cache: str | None = "out/labels.sqlite"
    audit_fraction: float = DEFAULT_AUDIT_FRACTION  # labels simulated again on another worker (trainer/labels/audit.py)

    def __post_init__(self):
        if not 0.0 <= self.audit_fraction <= 1.0:
            raise ConfigError(f"config key pool.audit_fraction: {self.audit_fraction!r} is not in [0, 1]")


SECTIONS = {"data": DataConfig, "model": ModelConfig, "deepsim": DeepSimConfig, "train": TrainSection,
            "pool": PoolSection}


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

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=False, width=120)

    @classmethod
    def from_dict(cls, d, source: str = "configuration") -> "TrainConfig":
        """A configuration from nested plain values (a parsed file, a checkpoint's), every value checked
        against its field's type; missing keys take their defaults. ``source`` (a file's name) starts every
        error message but the default's."""
        try:
            return cls._from_dict(d, source)
        except ConfigError as exc:
            if source == "configuration" or str(exc).startswith(f"{source}: "):
                raise
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def _from_dict(cls, d, source: str) -> "TrainConfig":
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: expected a mapping of sections, got {type(d).__name__}")
        kw = {}
        hints = typing.get_type_hints(cls)
        for k, v in d.items():
            if k in SECTIONS:
                if not isinstance(v, dict):
                    raise ConfigError(f"{source}: [{k}] must be a mapping of keys, got {type(v).__name__}")
                sub, sub_hints = SECTIONS[k], typing.get_type_hints(SECTIONS[k])
                for key in v:
                    if key not in sub_hints:
                        raise ConfigError(f"{source}: unknown config key {k}.{key} (known: {', '.join(sub_hints)})")
                kw[k] = sub(**{key: check_value(f"{k}.{key}", value, sub_hints[key]) for key, value in v.items()})
            elif k in hints:
                kw[k] = check_value(k, v, hints[k])
            else:
                raise ConfigError(f"{source}: unknown config section or key {k!r} (known: {', '.join(hints)})")
        return cls(**kw)


# ------------------------------------------------------------------------------------------ the type checker


def _type_name(tp) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(map(str, args))
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in args)
    if origin is list:
        return f"a list of {_type_name(args[0])}"
    return {bool: "a boolean (true or false)", int: "an integer", float: "a number", str: "a string"}.get(tp, str(tp))


def _fail(key: str, value, tp):
    raise ConfigError(f"config key {key}: {value!r} is not {_type_name(tp)}")


def check_value(key: str, value, tp):
    """``value`` (already typed, as from YAML/JSON, or text, as from an override) as type ``tp``, or a
    :class:`ConfigError` naming ``key``, the value and the type."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("null", "none")):
            if type(None) in args:
                return None
            _fail(key, value, tp)
        (inner,) = [a for a in args if a is not type(None)]
        return check_value(key, value, inner)
    if origin is Literal:
        if value not in args:
            _fail(key, value, tp)
        return value
    if origin is list:
        items = value
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                try:
                    items = json.loads(text)
                except ValueError:
                    import yaml

                    try:
                        items = yaml.safe_load(text)
                    except yaml.YAMLError:
                        _fail(key, value, tp)
            else:
                items = [s.strip() for s in text.split(",")] if text else []
        if not isinstance(items, (list, tuple)):
            _fail(key, value, tp)
        return [check_value(f"{key}[{i}]", v, args[0]) for i, v in enumerate(items)]
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        _fail(key, value, tp)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                pass
        _fail(key, value, tp)
    if tp is float:
        out = None
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            out = float(value)
        elif isinstance(value, str):
            try:
                out = float(value.strip())
            except ValueError:
                pass
        if out is None or not math.isfinite(out):
            _fail(key, value, tp)
        return out
    if tp is str:
        if isinstance(value, str):
            return value
        _fail(key, value, tp)
    raise TypeError(f"config key {key}: no checker for the field type {tp}")


# ------------------------------------------------------------------------------------------ named configurations


# Keys that older checkpoints may hold and that no longer exist (they had no effect on training).
REMOVED_KEYS = {"train": ("eval_every",)}


def checkpoint_config(checkpoint: dict) -> TrainConfig:
    """The configuration a checkpoint was trained with. Keys added since it was written take the value
    that reproduces it rather than today's default (``model.skips``: the plain deconvolution head);
    keys removed since (:data:`REMOVED_KEYS`) are dropped."""
    saved = {k: dict(v) if isinstance(v, dict) else v for k, v in checkpoint["config"].items()}
    for section, keys in REMOVED_KEYS.items():
        for key in keys:
            saved.get(section, {}).pop(key, None)
    return TrainConfig.from_dict({**saved, "model": {"skips": False, **saved.get("model", {})}}, "checkpoint")


def _paper(kind: str, test_split: str, lambda_o1: float, lambda_o2: float) -> TrainConfig:
    """The paper's setting on a real data set: from a trained base network (``model.init_checkpoint``),
    DeepSim's warm-up for 40 epochs and the joint stage for 25, ResNet-34, 224 crops, batch 128, Adam 5e-5, MANO,
    lambda_h 0.5, lambda_d 0.1, lambda_s 0.1; the object loss per data set; workers behind a router;
    Algorithm 1 as published (no DeepSim replay, no gate on the stability loss, its gradient to the hand
    and the object)."""
    return TrainConfig(
        name=kind, out_dir=f"out/{kind}",
        data=DataConfig(kind=kind, root=f"data/{kind}", test_split=test_split, mano_dir="models/mano", num_workers=8),
        model=ModelConfig(hand="mano", backbone="resnet34", image_size=224, deconv_channels=256,
                          skips=False),
        train=TrainSection(batch_size=128, lr=5e-5, joint_lr=5e-5, base_steps=0, warmup_epochs=40.0,
                           joint_epochs=25.0, lambda_o1=lambda_o1,
                           lambda_o2=lambda_o2, lambda_s=0.1, stability_gate_ae_mm=0.0,
                           stability_grad_to="hand_and_object"),
        deepsim=DeepSimConfig(replay_capacity=0),
        pool=PoolSection(local_workers=0, connect=["tcp/localhost:7447"]),
    )


def _named() -> dict[str, TrainConfig]:
    configs = [TrainConfig(), _paper("dexycb", "test", 0.0, 0.2), _paper("ho3d", "v2-", 0.2, 0.0)]
    return {c.name: c for c in configs}


NAMED = _named()


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    """``cfg`` with ``section.key=value`` (or ``key=value`` for the top-level keys) overrides applied,
    each value parsed by its field's type."""
    d = cfg.to_dict()
    hints = typing.get_type_hints(TrainConfig)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not section.key=value")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) == 1 and parts[0] in hints and parts[0] not in SECTIONS:
            d[parts[0]] = check_value(parts[0], value, hints[parts[0]])
            continue
        if len(parts) != 2 or parts[0] not in SECTIONS:
            raise ConfigError(f"unknown config key {key!r}: expected section.key with section one of "
                              f"{', '.join(SECTIONS)}, or one of {', '.join(k for k in hints if k not in SECTIONS)}")
        sub_hints = typing.get_type_hints(SECTIONS[parts[0]])
        if parts[1] not in sub_hints:
            raise ConfigError(f"unknown config key {key!r} (known in [{parts[0]}]: {', '.join(sub_hints)})")
        d[parts[0]][parts[1]] = check_value(key, value, sub_hints[parts[1]])
    return TrainConfig.from_dict(d)


def load_config(name_or_path: str, overrides: list[str] = ()) -> TrainConfig:
    """A named configuration (:data:`NAMED`) or a JSON/YAML file, with ``overrides`` applied."""
    if name_or_path in NAMED:
        cfg = TrainConfig.from_dict(NAMED[name_or_path].to_dict())  # a copy: NAMED stays as it is
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigError(f"no configuration {name_or_path!r}: not one of {', '.join(NAMED)} nor a file")
        text = path.read_text()
        try:
            if path.suffix in (".yml", ".yaml"):
                import yaml

                data = yaml.safe_load(text)
            else:
                data = json.loads(text)
        except Exception as exc:  # noqa: BLE001 - yaml.YAMLError or ValueError: one line either way
            raise ConfigError(f"{path}: not valid {'YAML' if path.suffix in ('.yml', '.yaml') else 'JSON'}: "
                              f"{str(exc).splitlines()[0]}") from None
        cfg = TrainConfig.from_dict(data, str(path))
    return apply_overrides(cfg, list(overrides))


def config_diff(old: TrainConfig, new: TrainConfig) -> list[str]:
    """``section.key: old -> new`` for every value that differs."""
    a, b = old.to_dict(), new.to_dict()
    out = []
    for k in b:
        if isinstance(b[k], dict):
            out += [f"{k}.{kk}: {a[k].get(kk)!r} -> {b[k][kk]!r}" for kk in b[k] if a[k].get(kk) != b[k][kk]]
        elif a.get(k) != b[k]:
            out.append(f"{k}: {a.get(k)!r} -> {b[k]!r}")
    return out
