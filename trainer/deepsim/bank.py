"""A label bank: many labelled hand-object configurations around many distinct grasps, made once through
the label service and kept on disk, to train and measure a DeepSim surrogate offline.

Every training grasp of the synthetic generator (procedural hand, default objects) contributes the
label groups DeepSim meets in training (``GROUPS``):

- ``gt``: the ground truth itself;
- ``noisy``: the grasp with the refinement benchmark's noise at its calibrated level (the test
  distribution);
- ``noisy_wide``: the same noise at a random multiple, log-uniform in ``WIDE_NOISE_RANGE`` (coverage on
  both sides of the calibrated level);
- ``perturbed``: the reference's easy group: the object moved by N(0, 5 cm) per axis and turned by a
  uniformly random rotation (mostly a free fall).

The bank is written in chunks of ``grasps_per_chunk`` grasps, each a function of (seed, chunk) alone, so
a run that is stopped resumes at the first missing chunk (and the label cache answers the labels of a
chunk that was cut short). While the workers simulate one chunk, the next one's grasps are synthesised.

A chunk file holds the configurations (per-joint rotations, shape, hand translation, object pose and
index; float32, camera frame, metres), the group and grasp id of every row, and the labels (SD, stable,
contact, PD, final object pose, status). Frames: the OpenCV camera frame, gravity +y.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from protocol import STATUS_OK, SimProfile

from ..training.randomness import perturb, step_generator
from ..training.device import torch_threads
from ..hand.lbs import axis_angle_to_matrix
from ..labels.jobs import stable_flags

GROUPS = ("gt", "noisy", "noisy_wide", "perturbed")
WIDE_NOISE_RANGE = (0.5, 2.0)
PERTURB_TRANS_STD_M = 0.05  # the reference's perturbed group
PERTURB_ROT_DEG = 180.0


@dataclass(frozen=True)
class BankSpec:
    """Labels per grasp in each group, and the chunking."""

    noisy: int = 30
    noisy_wide: int = 10
    perturbed: int = 9
    grasps_per_chunk: int = 250

    @property
    def per_grasp(self) -> int:
        return 1 + self.noisy + self.noisy_wide + self.perturbed


@dataclass
class BankRows:
    """Rows of the bank (one chunk or all): configurations, provenance and labels."""

    rot: np.ndarray  # (N, 16, 3, 3) per-joint rotations, joint 0 the global one
    betas: np.ndarray  # (N, n_shape)
    trans: np.ndarray  # (N, 3)
    obj_rot: np.ndarray  # (N, 3, 3)
    obj_trans: np.ndarray  # (N, 3)
    obj_index: np.ndarray  # (N,) into the bank's object names
    group: np.ndarray  # (N,) index into GROUPS
    grasp: np.ndarray  # (N,) the grasp's index in the generator
    noise_scale: np.ndarray  # (N,) the noise multiple (0 for gt and perturbed)
    ok: np.ndarray  # (N,) the simulation succeeded
    sd_m: np.ndarray  # (N,) SD, NaN where not ok
    stable: np.ndarray
    contact: np.ndarray
    penetration_m: np.ndarray
    final_trans: np.ndarray  # (N, 3)
    final_rot: np.ndarray  # (N, 3, 3)

    def __len__(self) -> int:
        return len(self.rot)

    def config(self, idx=None):
        """The rows ``idx`` as a refinement :class:`~trainer.labels.configs.Config` of tensors."""
        from ..labels.configs import Config

        idx = slice(None) if idx is None else idx
        t = lambda a: torch.as_tensor(a[idx])  # noqa: E731
        return Config(t(self.rot), t(self.betas), t(self.trans), t(self.obj_rot), t(self.obj_trans),
                      t(self.obj_index).long())

    def subset(self, idx) -> "BankRows":
        return BankRows(*(getattr(self, f.name)[idx] for f in fields(self)))

    @classmethod
    def concat(cls, parts: list["BankRows"]) -> "BankRows":
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    def save(self, path: Path) -> None:
        from simworker.results import write_npz_atomic

        write_npz_atomic(path, {f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: Path) -> "BankRows":
        with np.load(path, allow_pickle=False) as d:
            return cls(*(d[f.name] for f in fields(cls)))


def chunk_configs(hand, g: dict[str, np.ndarray], spec: BankSpec, noise, seed: int, chunk: int):
    """Every row of one chunk: (Config, group, grasp, noise_scale), drawn from (seed, chunk) alone."""
    from ..labels.configs import Config

    n = len(g["pose"])
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    gt = Config(axis_angle_to_matrix(hand.axis_angle(t(g["pose"]))), t(g["betas"]), t(g["trans"]), t(g["obj_rot"]),
                t(g["obj_trans"]), torch.tensor(g["obj_index"]))

    def rep(k: int) -> Config:
        return gt.select(torch.arange(n).repeat_interleave(k))

    parts, group, grasp, scale = [gt], [np.zeros(n, int)], [g["grasp"]], [np.zeros(n)]
    if spec.noisy:
        parts.append(noise.apply(rep(spec.noisy), step_generator(seed, chunk, 1)))
        group.append(np.full(n * spec.noisy, 1))
        grasp.append(np.repeat(g["grasp"], spec.noisy))
        scale.append(np.ones(n * spec.noisy))
    if spec.noisy_wide:
        m = n * spec.noisy_wide
        lo, hi = np.log(WIDE_NOISE_RANGE[0]), np.log(WIDE_NOISE_RANGE[1])
        k = np.exp(np.random.default_rng([seed, chunk, 2]).uniform(lo, hi, m))
        base = rep(spec.noisy_wide)
        unit = noise.apply(base, step_generator(seed, chunk, 3))  # the calibrated noise, then scaled per row
        parts.append(_scale_noise(base, unit, torch.tensor(k, dtype=torch.float32)))
        group.append(np.full(m, 2))
        grasp.append(np.repeat(g["grasp"], spec.noisy_wide))
        scale.append(k)
    if spec.perturbed:
        base = rep(spec.perturbed)
        prot, ptrans = perturb(base.obj_rot, base.obj_trans, PERTURB_TRANS_STD_M, PERTURB_ROT_DEG,
                               step_generator(seed, chunk, 4))
        parts.append(Config(base.rot, base.betas, base.trans, prot, ptrans, base.obj_index))
        group.append(np.full(n * spec.perturbed, 3))
        grasp.append(np.repeat(g["grasp"], spec.perturbed))
        scale.append(np.zeros(n * spec.perturbed))
    return Config.cat(parts), np.concatenate(group), np.concatenate(grasp), np.concatenate(scale)


def _scale_noise(base, noisy, k: torch.Tensor):
    """``base`` moved ``k`` times as far as ``noisy`` is from it, per row: the rotation noise scaled on
    its axis-angle, the translations linearly (the noise is Gaussian in these coordinates)."""
    from scipy.spatial.transform import Rotation

    from ..labels.configs import Config

    def log(m: torch.Tensor) -> torch.Tensor:
        return torch.tensor(Rotation.from_matrix(m.double().numpy()).as_rotvec(), dtype=m.dtype)

    def rot(r0, r1, left: bool):
        d = r1 @ r0.transpose(-1, -2) if left else r0.transpose(-1, -2) @ r1
        shape = d.shape
        d = axis_angle_to_matrix(log(d.reshape(-1, 3, 3)).reshape(*shape[:-2], 3)
                                 * k.reshape(-1, *([1] * (len(shape) - 2))))
        return d @ r0 if left else r0 @ d

    hand_rot = torch.cat([rot(base.rot[:, :1], noisy.rot[:, :1], True), rot(base.rot[:, 1:], noisy.rot[:, 1:], False)], 1)
    return Config(hand_rot, base.betas, base.trans + k[:, None] * (noisy.trans - base.trans),
                  rot(base.obj_rot, noisy.obj_rot, True), base.obj_trans + k[:, None] * (noisy.obj_trans - base.obj_trans),
                  base.obj_index)


def rows_of(cfg, group, grasp, scale, results) -> BankRows:
    ok = np.array([r.status == STATUS_OK for r in results])
    nan3 = np.full(3, np.nan)
    return BankRows(cfg.rot.numpy(), cfg.betas.numpy(), cfg.trans.numpy(), cfg.obj_rot.numpy(), cfg.obj_trans.numpy(),
                    cfg.obj_index.numpy(), group.astype(np.int8), grasp.astype(np.int32), scale.astype(np.float32), ok,
                    np.array([r.displacement_m if k else np.nan for r, k in zip(results, ok)]),
                    stable_flags(results),
                    np.array([bool(r.contact) and k for r, k in zip(results, ok)]),
                    np.array([r.penetration_m if k else np.nan for r, k in zip(results, ok)]),
                    np.stack([np.asarray(r.final_trans, float) if k else nan3 for r, k in zip(results, ok)]),
                    np.stack([np.asarray(r.final_rot, float) if k else np.full((3, 3), np.nan)
                              for r, k in zip(results, ok)]))


def chunk_path(out: Path, seed: int, spec: BankSpec, chunk: int) -> Path:
    return out / f"bank-seed{seed}-g{spec.grasps_per_chunk}-{spec.per_grasp}pg" / f"chunk-{chunk:05d}.npz"


def build_bank(out: Path, labels, hand, table, noise, profile: SimProfile, num_grasps: int, seed: int = 0,
               spec: BankSpec = BankSpec(), say=print, hand_args: tuple = ("procedural",)) -> list[Path]:
    """Make every missing chunk of a bank of ``num_grasps`` training grasps (generator seed ``seed``) of
    the hand ``hand`` (which ``load_hand(*hand_args)`` loads); returns the chunk files in order. The next chunk's grasps are synthesised while the workers simulate."""
    n_chunks = -(-num_grasps // spec.grasps_per_chunk)
    paths = [chunk_path(out, seed, spec, c) for c in range(n_chunks)]
    todo = [c for c, p in enumerate(paths) if not p.is_file()]
    if not todo:
        return paths
    from ..labels.configs import submit_configs

    paths[0].parent.mkdir(parents=True, exist_ok=True)
    objects, topology = table.assets(), hand.topology()
    t0, done_labels, pending = time.perf_counter(), 0, None

    def finish(p):
        nonlocal done_labels
        c, cfg, group, grasp, scale, futures = p
        rows = rows_of(cfg, group, grasp, scale, [f.result() for f in futures])
        rows.save(paths[c])
        done_labels += len(rows)
        el = time.perf_counter() - t0
        say(f"  bank chunk {c + 1}/{n_chunks}: {len(rows)} labels, {int((~rows.ok).sum())} failed; "
            f"{done_labels} labels in {el:.0f} s ({done_labels / el:.0f}/s)")

    def grasp_range(c):
        lo = c * spec.grasps_per_chunk
        return range(lo, min(num_grasps, lo + spec.grasps_per_chunk))

    # Grasp synthesis holds the GIL most of the time: in this process it would starve the pool's dispatch
    # thread (the workers idled at a fifth of a core). One spawned process makes the next chunk's grasps;
    # the first chunk's are made here while that process starts (the workers have nothing to do yet, and
    # its start, torch's import included, took seconds).
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        def grasps_of(k):  # the helper's future of todo[k]'s grasps, or None past the end
            return ex.submit(_grasps_job, hand_args, table.names, seed, grasp_range(todo[k])) if k < len(todo) else None

        later = grasps_of(1)
        for k, c in enumerate(todo):
            if k == 0:  # here, with one thread as in the helper: the bits do not depend on where it ran
                with torch_threads(1):
                    g = _grasps_job(hand_args, table.names, seed, grasp_range(c))
            else:
                g, later = later.result(), grasps_of(k + 1)
            cfg, group, grasp, scale = chunk_configs(hand, g, spec, noise, seed, c)
            futures = submit_configs(labels, cfg, objects, topology, profile, f"bank{seed}-{c}", hand)
            if pending is not None:
                finish(pending)
            pending = (c, cfg, group, grasp, scale, futures)
        finish(pending)
    return paths


_GENERATORS: dict = {}


def _grasps_job(hand_args: tuple, names: list[str], seed: int, indices) -> dict[str, np.ndarray]:
    """grasp_arrays in a helper process (or, for the first chunk, in this one), its generator kept between
    calls; one torch thread. The hand is loaded there from
    ``load_hand(*hand_args)``: pickling the model itself would move its tensors to shared memory, under
    the numpy views the caller holds (its topology's arrays)."""
    from ..data.synth import SynthGenerator
    from ..hand import load_hand
    from ..data.grasp_sets import grasp_arrays

    torch.set_num_threads(1)
    key = (hand_args, tuple(names), seed)
    if key not in _GENERATORS:
        _GENERATORS[key] = SynthGenerator(load_hand(*hand_args), names, seed, image_size=64)
    return grasp_arrays(_GENERATORS[key], indices, names)


def load_bank(paths: list[Path]) -> BankRows:
    return BankRows.concat([BankRows.load(p) for p in paths])


# ------------------------------------------------------------------------------------------ a bank's folder

MANIFEST = "bank.json"
# The refinement benchmark's noise calibrated on the procedural hand's held-out grasps to the paper's MJE
# 1.12 cm and SMCE 1.70 cm (benchmarks/refine_gain.py's calibration; the shipped surrogate's bank used it).
CALIBRATED_NOISE = {"hand_rot_rad": 0.0640163, "finger_rad": 0.1280326, "root_m": 0.0085200, "obj_rot_rad": 0.0993997,
                    "obj_trans_m": 0.0085200}


@dataclass
class BankManifest:
    """What a bank folder holds, written by ``trainer bank`` and read by ``trainer fit-surrogate``: the
    hand (``load_hand(hand, mano_dir)``), the objects, the profile its labels came from, the generator's
    seed, the spec, the noise and how many grasps were asked for."""

    hand: str
    mano_dir: str | None
    objects: list[str]
    profile: str
    seed: int
    spec: dict
    noise: dict
    grasps: int
    sdf_resolution: int = 48

    def save(self, folder: Path) -> None:
        import json

        (Path(folder) / MANIFEST).write_text(json.dumps(self.__dict__, indent=1) + "\n")

    @classmethod
    def load(cls, folder: Path) -> "BankManifest":
        import json

        path = Path(folder) / MANIFEST
        if not path.is_file():
            raise FileNotFoundError(f"{folder}: no {MANIFEST} (a folder that `trainer bank` wrote)")
        return cls(**json.loads(path.read_text()))

    @property
    def bank_spec(self) -> BankSpec:
        return BankSpec(**self.spec)

    def chunk_files(self, folder: Path) -> list[Path]:
        """The chunks that exist, in order (a bank being made has fewer than asked for)."""
        n = -(-self.grasps // self.bank_spec.grasps_per_chunk)
        return [p for p in (chunk_path(Path(folder), self.seed, self.bank_spec, c) for c in range(n)) if p.is_file()]
