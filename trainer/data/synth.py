"""The embedded synthetic data set: rendered hand-object grasps with ground truth and simulated stability.

``trainer synth --out DIR --num N`` writes ``DIR/samples/<i:06d>.npz`` (one per sample, written
atomically once its stability label is known) and ``DIR/manifest.json``. Sample ``i`` is a pure
function of ``(seed, i)``: its object, grasp, camera, lighting and background all come from a random
generator seeded with both, so an interrupted run resumed later (it skips the samples on disk) ends
with exactly the data set an uninterrupted run writes.

Frames: the simulation frame is the camera frame (OpenCV, gravity +y). A grasp is synthesised in the
object's frame (:mod:`trainer.data.grasp`), then object and hand are placed in the camera frame with an
object orientation drawn by the data set's ``views``, their centre on the optical axis at 40-70 cm; the
intrinsics put them in the middle of the image with a random focal length. ``views``:

- ``any`` (the default): the object's orientation uniform on SO(3), so the grasp is seen from every side
  and held at every angle to gravity;
- ``upright``: a camera circling an upright object, nearer to table-top captures such as DexYCB's: the
  object's +z up (camera -y, against gravity), turned about the vertical by a uniform yaw, seen from above
  at an elevation in ``UPRIGHT_ELEVATION_DEG`` and rolled about the optical axis by at most
  ``UPRIGHT_ROLL_DEG``. Its rotations have one wide degree of freedom instead of three.

Split: about 20% of the samples (by their own random draw) form the test set, which keeps only
ground-truth-stable grasps, as the paper does for DexYCB; the train set keeps everything.
"""

from __future__ import annotations

import collections
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from protocol import SimJob, SimProfile
from simworker.results import write_npz_atomic

from ..geometry import random_rotations
from ..labels.repairs import settle_rows
from ..hand import HandModel
from ..hand.lbs import axis_angle_to_matrix
from ..objects import ObjectModel, load_object
from .crop import project
from .grasp import GraspSynthesizer, ObjectSDF
from .sample import HandObjectSample

from .synth_spec import DEFAULT_OBJECTS, TEST_FRACTION, VIEWS

GENERATOR_VERSION = 1
UPRIGHT_ELEVATION_DEG = (0.0, 45.0)  # the camera above the grasp, looking down by this much
UPRIGHT_ROLL_DEG = 15.0  # the most roll about the optical axis
SD_HISTOGRAM_EDGES_M = [0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 1.0, float("inf")]


def sample_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    return np.random.default_rng([seed, index, stream])


def in_test_split(seed: int, index: int, test_fraction: float = TEST_FRACTION) -> bool:
    """Whether sample ``index`` is a test sample: its own draw, so a sample's split never depends on ``num``."""
    return sample_rng(seed, index, 1).random() < test_fraction


@dataclass
class Scene:
    """One sample before rendering and labelling."""

    index: int
    obj: ObjectModel
    kind: str
    pose: np.ndarray  # (48,) camera frame hand parameters
    betas: np.ndarray
    trans: np.ndarray
    verts: np.ndarray  # (V, 3) camera frame
    joints3d: np.ndarray  # (21, 3)
    obj_rot: np.ndarray
    obj_trans: np.ndarray
    K: np.ndarray
    skin_rgba: tuple
    obj_rgba: tuple
    background: np.ndarray  # (2, 3) gradient colours
    light: np.ndarray  # (3,) direction


def object_to_camera(hand: HandModel, pose, betas, trans, rot_o: np.ndarray, trans_o: np.ndarray):
    """Hand parameters in the object frame -> camera frame (x_cam = R_o x_obj + t_o). The hand model
    rotates about its root joint J0, hence trans' = R_o (J0 + trans) + t_o - J0."""
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)[None]  # noqa: E731
    with torch.no_grad():
        j0 = hand(torch.zeros(1, 48, dtype=torch.float64), t(betas)).joints16[0, 0].numpy()
    g = axis_angle_to_matrix(t(pose[:3]))[0].numpy()
    from scipy.spatial.transform import Rotation

    pose_c = np.concatenate([Rotation.from_matrix(rot_o @ g).as_rotvec(), pose[3:]])
    trans_c = rot_o @ (j0 + trans) + trans_o - j0
    return pose_c, trans_c


def check_views(views: str) -> None:
    if views not in VIEWS:
        raise ValueError(f"unknown views {views!r}; have {', '.join(VIEWS)}")


def upright_rotation(rng: np.random.Generator) -> np.ndarray:
    """Object frame -> camera frame for the ``upright`` views: R = Rz(roll) Rx(elevation) Ry(yaw) Rx(90 deg),
    all about the camera's axes. Rx(90 deg) takes the object's +z to the camera's -y (up); Ry turns it about
    the vertical; Rx(e) tilts up to (0, -cos e, -sin e), the up direction seen by a camera that looks down by
    e; Rz rolls the image."""
    from scipy.spatial.transform import Rotation

    yaw = rng.uniform(0.0, 360.0)
    elevation = rng.uniform(*UPRIGHT_ELEVATION_DEG)
    roll = rng.uniform(-UPRIGHT_ROLL_DEG, UPRIGHT_ROLL_DEG)
    r = Rotation.from_euler("x", 90.0, degrees=True)
    for axis, angle in (("y", yaw), ("x", elevation), ("z", roll)):
        r = Rotation.from_euler(axis, angle, degrees=True) * r
    return r.as_matrix()


class SynthGenerator:
    def __init__(self, hand: HandModel, objects: list[str], seed: int, image_size: int, views: str = "any"):
        check_views(views)
        self.views = views
        self.hand = hand.double()
        self.synth = GraspSynthesizer(hand)
        self.objects = [load_object(n) for n in objects]
        self.sdfs = [ObjectSDF(o) for o in self.objects]
        self.seed = seed
        self.image_size = image_size

    def scene(self, index: int) -> Scene:
        rng = sample_rng(self.seed, index)
        k = int(rng.integers(len(self.objects)))
        obj, sdf = self.objects[k], self.sdfs[k]
        g = self.synth.synthesize(obj, sdf, rng)
        rot_o = random_rotations(1, torch.Generator().manual_seed(int(rng.integers(2**62))), torch.float64)[0].numpy()
        # The uniform draw is made (and discarded) for upright views too: sample i of an upright data set is the
        # scene it was when the docs' upright figures were measured.
        if self.views == "upright":
            rot_o = upright_rotation(rng)
        # Centre hand and object on the optical axis at a random distance.
        t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)[None]  # noqa: E731
        with torch.no_grad():
            v_obj = self.hand(t(g.pose), t(g.betas), t(g.trans)).verts[0].numpy()
        centre = np.concatenate([v_obj, obj.verts]).mean(0)
        z = rng.uniform(0.4, 0.7)
        trans_o = np.array([0.0, 0.0, z]) - rot_o @ centre + rng.normal(0, 0.01, 3)
        pose_c, trans_c = object_to_camera(self.hand, g.pose, g.betas, g.trans, rot_o, trans_o)
        with torch.no_grad():
            out = self.hand(t(pose_c), t(g.betas), t(trans_c))
        verts, joints = out.verts[0].numpy(), out.joints[0].numpy()
        # Focal length so that hand and object span 55-80% of the image.
        pts = np.concatenate([verts, obj.verts @ rot_o.T + trans_o])
        xy = pts[:, :2] / pts[:, 2:3]
        span = max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]))
        s = self.image_size
        f = rng.uniform(0.55, 0.8) * s / max(span, 1e-3)
        c = s / 2 + rng.uniform(-0.04, 0.04, 2) * s - f * xy.mean(0)
        K = np.array([[f, 0.0, c[0]], [0.0, f, c[1]], [0.0, 0.0, 1.0]])
        skin = tuple(np.clip(np.array([0.87, 0.68, 0.58]) * rng.uniform(0.55, 1.1), 0, 1)) + (1.0,)
        colour = tuple(rng.uniform(0.1, 0.95, 3)) + (1.0,)
        light = rng.normal(size=3) + [0.0, 1.5, 1.0]
        return Scene(index, obj, g.kind, pose_c, g.betas, trans_c, verts, joints, rot_o, trans_o, K, skin, colour,
                     rng.uniform(0.0, 1.0, (2, 3)), light / np.linalg.norm(light))

    def job(self, sc: Scene, topology_hash: str, profile: SimProfile) -> SimJob:
        return SimJob.of(str(sc.index), hand_verts=sc.verts, hand=topology_hash, obj=sc.obj.hash, obj_rot=sc.obj_rot,
                         obj_trans=sc.obj_trans, profile=profile)


def render_scene(renderer, sc: Scene, hand_faces: np.ndarray):
    """RGB image with a gradient background, and the segmentation (0 hand, 1 object, -1 background)."""
    from ..pictures.render import MeshSpec

    meshes = [MeshSpec(sc.verts, hand_faces, sc.skin_rgba),
              MeshSpec(sc.obj.verts @ sc.obj_rot.T + sc.obj_trans, sc.obj.faces, sc.obj_rgba)]
    rgb, seg = renderer.render(meshes, sc.K, segmentation=True, light_dir=sc.light)
    h = rgb.shape[0]
    ramp = np.linspace(0, 1, h)[:, None, None]
    bg = (sc.background[0] * (1 - ramp) + sc.background[1] * ramp) * 255
    rgb = np.where(seg[..., None] < 0, bg.astype(np.uint8).repeat(rgb.shape[1], axis=1), rgb)
    return rgb.astype(np.uint8), seg


def bbox_of(points_2d: np.ndarray, size: int) -> np.ndarray:
    lo = np.clip(points_2d.min(0), 0, size)
    hi = np.clip(points_2d.max(0), 0, size)
    return np.array([lo[0], lo[1], hi[0], hi[1]])


def sample_arrays(sc: Scene, rgb: np.ndarray, result) -> dict:
    joints2d = project(sc.joints3d, sc.K)
    obj_pts = sc.obj.verts @ sc.obj_rot.T + sc.obj_trans
    box = bbox_of(np.concatenate([project(sc.verts, sc.K), project(obj_pts, sc.K)]), rgb.shape[1])
    return {
        "image": rgb, "K": sc.K, "joints3d": sc.joints3d, "joints2d": joints2d, "hand_pose": sc.pose,
        "hand_betas": sc.betas, "hand_trans": sc.trans, "hand_verts": sc.verts,
        "obj_name": np.array(sc.obj.name), "obj_rot": sc.obj_rot, "obj_trans": sc.obj_trans, "bbox": box,
        "kind": np.array(sc.kind), **sample_arrays_labels(result),
    }


def sample_path(out: Path, index: int) -> Path:
    return Path(out) / "samples" / f"{index:06d}.npz"


def generate(out: Path, num: int, seed: int, image_size: int, labeller, hand: HandModel, profile: SimProfile,
             objects: list[str] | None = None, chunk: int = 32, progress=None, log=print,
             test_fraction: float = TEST_FRACTION, views: str = "any") -> dict:
    """Write the data set (resuming), then the manifest; returns the manifest. ``test_fraction``: the share
    of samples in the test split (1.0: a held-out test set, all of it test); the samples themselves do not
    depend on it, only the manifest's splits. ``views``: see the module's docstring. Resuming a data set
    whose manifest has another seed, image size or ``views`` is refused (its samples are other scenes)."""
    from ..pictures.render import MeshRenderer

    if not 0.0 <= test_fraction <= 1.0:
        raise ValueError(f"test_fraction must be in [0, 1], got {test_fraction}")
    check_views(views)
    out = Path(out)
    if (out / "manifest.json").is_file():
        old = json.loads((out / "manifest.json").read_text())
        old.setdefault("views", "any")  # manifests written before views existed
        for key, value in (("seed", seed), ("image_size", image_size), ("views", views)):
            if old.get(key) != value:
                raise ValueError(f"{out} holds a data set with {key}={old.get(key)!r}, not {value!r}: "
                                 f"use another folder")
    (out / "samples").mkdir(parents=True, exist_ok=True)
    for stale in (out / "samples").glob(".*.tmp"):  # left by a run killed while writing
        stale.unlink()
    objects = objects or DEFAULT_OBJECTS
    gen = SynthGenerator(hand, objects, seed, image_size, views)
    topology = hand.topology()
    labeller.add_assets(topology, *(o.as_asset() for o in gen.objects))
    faces = hand.faces.cpu().numpy()
    todo = [i for i in range(num) if not sample_path(out, i).exists()]
    if progress:
        progress(num - len(todo))
    t0 = time.perf_counter()
    answered_by: dict[int, str] = {}  # sample -> the worker that labelled it (the audit may quarantine it later)
    with MeshRenderer(image_size, image_size) as renderer:
        for start in range(0, len(todo), chunk):
            scenes = [gen.scene(i) for i in todo[start:start + chunk]]
            jobs = [gen.job(sc, topology.hash, profile) for sc in scenes]
            futures = labeller.submit_many(jobs)
            images = [render_scene(renderer, sc, faces)[0] for sc in scenes]  # while the pool simulates
            results = settle_rows(labeller, jobs, [f.result() for f in futures]).results
            for sc, rgb, r in zip(scenes, images, results):
                write_npz_atomic(sample_path(out, sc.index), sample_arrays(sc, rgb, r), compress=True)
                answered_by[sc.index] = r.worker_id
                if progress:
                    progress(1)
    relabel_written(out, labeller, gen, topology.hash, profile, answered_by)
    manifest = write_manifest(out, num, seed, image_size, hand, topology.hash, objects, profile,
                              generated=len(todo), seconds=time.perf_counter() - t0, test_fraction=test_fraction,
                              views=views)
    return manifest


def relabel_written(out: Path, labeller, gen: "SynthGenerator", topology_hash: str, profile: SimProfile,
                    answered_by: dict[int, str]) -> int:
    """After the audit's repairs still running (``SimPool.wait_repairs``): the samples already written whose
    label the audit replaced, or that a worker quarantined since labelled, get the settled label
    (trainer/labels/repairs.py) in place; how many were rewritten. A row that could not be simulated again
    is written with status error (left out of both splits' stable counts, never a label)."""
    pool = getattr(labeller, "pool", labeller)
    if not hasattr(pool, "wait_repairs") or not answered_by:
        return 0
    pool.wait_repairs(None, "before the manifest")
    bad = pool.quarantined()
    todo = [i for i, w in answered_by.items() if (w and w in bad) or str(i) in pool.corrections]
    if not todo:
        return 0
    from protocol import STATUS_OK, SimResult

    jobs = [gen.job(gen.scene(i), topology_hash, profile) for i in todo]
    first = [SimResult(job_id=str(i), status=STATUS_OK, worker_id=answered_by[i]) for i in todo]
    s = settle_rows(labeller, jobs, first)
    for k in s.changed:
        path = sample_path(out, todo[k])
        with np.load(path, allow_pickle=False) as d:
            arrays = dict(d)
        fresh = sample_arrays_labels(s.results[k])
        arrays.update(fresh)
        write_npz_atomic(path, arrays, compress=True)
    return len(s.changed)


def sample_arrays_labels(result) -> dict:
    """The label fields of a sample (see :func:`sample_arrays`)."""
    return {"status": np.array(result.status), "gt_stable": np.array(bool(result.stable)),
            "gt_displacement_m": np.array(result.displacement_m), "gt_contact": np.array(bool(result.contact)),
            "gt_penetration_m": np.array(result.penetration_m)}


def write_manifest(out: Path, num: int, seed: int, image_size: int, hand: HandModel, topology_hash: str,
                   objects: list[str], profile: SimProfile, generated: int, seconds: float,
                   test_fraction: float = TEST_FRACTION, views: str = "any") -> dict:
    kinds = collections.Counter()
    statuses = collections.Counter()
    sd, train, test, excluded = [], [], [], []
    stable_by_kind = collections.Counter()
    for i in range(num):
        with np.load(sample_path(out, i), allow_pickle=False) as d:
            kind, status, stable = str(d["kind"]), str(d["status"]), bool(d["gt_stable"])
            disp = float(d["gt_displacement_m"])
        kinds[kind] += 1
        statuses[status] += 1
        stable_by_kind[kind] += stable
        if status == "ok":
            sd.append(disp)
        if in_test_split(seed, i, test_fraction):
            (test if stable and status == "ok" else excluded).append(i)
        else:
            train.append(i)
    hist, _ = np.histogram(np.array(sd), bins=SD_HISTOGRAM_EDGES_M)
    ok = statuses.get("ok", 0)
    manifest = {
        "generator_version": GENERATOR_VERSION,
        "num": num, "seed": seed, "image_size": image_size, "views": views, "test_fraction": test_fraction,
        "hand_model": hand.name, "hand_topology": topology_hash, "objects": objects,
        "profile": profile.name, "profile_hash": profile.hash, "profile_json": json.loads(profile.to_json()),
        "status": dict(statuses), "kinds": dict(kinds), "stable_by_kind": dict(stable_by_kind),
        "stable_fraction": (sum(stable_by_kind.values()) / ok) if ok else None,
        "sd_histogram": {"edges_m": SD_HISTOGRAM_EDGES_M[:-1] + ["inf"], "counts": hist.tolist()},
        "splits": {"train": train, "test": test}, "test_excluded_unstable": excluded,
        "last_run": {"generated": generated, "seconds": round(seconds, 2)},
    }
    (Path(out) / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


class SyntheticDataset:
    """Samples of a split of a generated data set, as HandObjectSample (loaded lazily)."""

    def __init__(self, root: str | Path, split: str = "train"):
        self.root = Path(root)
        path = self.root / "manifest.json"
        if not path.is_file():
            raise FileNotFoundError(f"no synthetic data set at {self.root} (missing {path}); make one with "
                                    f"`trainer synth --out {self.root} --num N --local-workers 2`")
        self.manifest = json.loads(path.read_text())
        if split not in self.manifest["splits"]:
            raise ValueError(f"unknown split {split!r}; have {sorted(self.manifest['splits'])}")
        self.indices = self.manifest["splits"][split]
        self.split = split

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> HandObjectSample:
        i = self.indices[k]
        with np.load(sample_path(self.root, i), allow_pickle=False) as d:
            a = {key: d[key] for key in d.files}
        return HandObjectSample(
            sample_id=f"synth/{i:06d}", image=a["image"], K=a["K"], joints3d=a["joints3d"], joints2d=a["joints2d"],
            obj_name=str(a["obj_name"]), obj_rot=a["obj_rot"], obj_trans=a["obj_trans"], bbox=a["bbox"],
            hand_model=self.manifest["hand_model"], hand_pose=a["hand_pose"], hand_betas=a["hand_betas"],
            hand_trans=a["hand_trans"], hand_verts=a["hand_verts"],
            gt_stable=bool(a["gt_stable"]) if str(a["status"]) == "ok" else None,
            gt_displacement_m=float(a["gt_displacement_m"]), meta={"kind": str(a["kind"]), "index": i},
        )
