"""Physics refinement straight from the simulator: for every prediction, a search over the object's 6-D
pose (and optionally the hand's root translation and global rotation) that asks the simulator itself.

The objective of a candidate, in centimetres (docs/refine.md):

    cost = SD + proximity_weight * (|dt_obj|^2 + (lever * |dr_obj|)^2 + |dt_hand|^2 + (lever * |dr_hand|)^2) / 1 cm

SD the simulated displacement (a failed simulation counts as the profile's free fall, a larger SD is capped
there), dt a move of the object's centre or of the hand's root, dr the angle turned about it (radians),
``lever`` the radius at which a turn counts as the arc it sweeps (5 cm by default), all in cm. With the
weight at 1 a 1 cm move costs as much as 1 cm of SD, a 3 mm move 0.09 cm: small moves are nearly free,
large ones only pay where they stop a fall.

The search is the cross-entropy method: ``rounds`` rounds of ``budget // rounds`` candidates per sample,
Gaussian about the elite mean, the first candidate of the first round the input itself; the elite of a
round is drawn from its candidates and the best one seen so far. The best candidate seen is the answer,
so under the profile that drives the search no output costs more than its input. The scoring profile
(the exact one by default) then simulates the input and the ``finalists`` (4) best candidates the search
saw; the finalist of the lowest scored cost is the answer, and where even it scores worse on the
objective than the input, the input is kept: no output is worse than its input under the profile that
reports the result. (The fast profile's stable side differs from the exact one's on about a fifth of the
poses the search lands on, which sit near the stability threshold: choosing among several finalists
with the exact profile recovers many of them.)

Every sample's candidates come from its own generator (the seed and its row), so the result does not
depend on how the rows are split into chunks or how many workers answer. Moves are in the camera frame:
the object turns about its centre (the mean of its surface samples), the hand about its root joint
(``joints3d[:, 0]``; the mean of its vertices when the file has no joints).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from protocol import STATUS_OK, HandTopology, SimJob, SimProfile, get_profile
from protocol.profile import HAND_GEOMETRY_RIGID

CM = 0.01  # metres in a centimetre: the objective's unit


@dataclass(frozen=True)
class SearchOptions:
    """How the search runs (docs/refine.md). Lengths in metres, angles in radians."""

    budget: int = 128  # simulations per sample under the driving profile, the input's own included
    rounds: int = 4
    elite: int | None = None  # candidates the next round's mean and spread come from (None: 3/16 of a round's, >= 2)
    hand: bool = False  # also search the hand's root translation and global rotation
    proximity_weight: float = 1.0  # SD centimetres per centimetre squared of move (see the module docstring)
    lever_m: float = 0.05
    obj_trans_sigma_m: float = 0.003  # the first round's spread
    obj_rot_sigma_rad: float = 0.05
    hand_trans_sigma_m: float = 0.003
    hand_rot_sigma_rad: float = 0.03
    profile: str = "deepsimho-v1-fast"  # drives the search
    score_profile: str = "deepsimho-v1"  # scores the input and the answer
    finalists: int = 4  # the driving profile's best candidates that the scoring profile simulates to choose from
    seed: int = 0
    chunk: int = 32  # rows searched together: each round's candidates of a chunk go out in one submission
    parallel_chunks: int = 2  # chunks in flight, so that the workers do not wait at the end of a round

    def __post_init__(self):
        for name in ("budget", "rounds", "n_elite", "chunk", "parallel_chunks", "finalists"):
            if getattr(self, name) < 1:
                raise ValueError(f"search: {name} must be at least 1, got {getattr(self, name)}")
        if self.budget < 2 * self.rounds:
            raise ValueError(f"search: a budget of {self.budget} simulations cannot fill {self.rounds} rounds of at "
                             "least 2 candidates")
        if self.finalists >= self.budget:
            raise ValueError(f"search: finalists ({self.finalists}) must be fewer than the budget ({self.budget})")
        if self.n_elite >= self.budget // self.rounds:
            raise ValueError(f"search: elite ({self.n_elite}) must be fewer than the candidates per round "
                             f"({self.budget // self.rounds})")
        for name in ("proximity_weight", "lever_m", "obj_trans_sigma_m", "obj_rot_sigma_rad", "hand_trans_sigma_m",
                     "hand_rot_sigma_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"search: {name} must be a finite number >= 0, got {v}")
        for name in ("profile", "score_profile"):
            get_profile(getattr(self, name))  # KeyError naming the known profiles

    @property
    def n_elite(self) -> int:
        return self.elite if self.elite is not None else max(2, round(3 * self.per_round / 16))

    @property
    def dims(self) -> int:
        return 12 if self.hand else 6

    @property
    def per_round(self) -> int:
        return self.budget // self.rounds

    def sigma0(self) -> np.ndarray:
        s = [self.obj_trans_sigma_m] * 3 + [self.obj_rot_sigma_rad] * 3
        if self.hand:
            s += [self.hand_trans_sigma_m] * 3 + [self.hand_rot_sigma_rad] * 3
        return np.array(s)


# ------------------------------------------------------------------------------------------ moves


def _rotvec(r: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(*r.shape[:-1], 3, 3)


@dataclass
class Rows:
    """The rows being searched: what a move acts on."""

    verts: np.ndarray  # (N, V, 3)
    joints: np.ndarray | None  # (N, 21, 3)
    pivot: np.ndarray  # (N, 3) the hand's root
    obj_rot: np.ndarray  # (N, 3, 3)
    obj_trans: np.ndarray  # (N, 3)
    obj_centre: np.ndarray  # (N, 3) the object's centre in its own frame
    obj_hash: list[str]

    @classmethod
    def of(cls, verts: np.ndarray, joints: np.ndarray | None, obj_rot: np.ndarray, obj_trans: np.ndarray,
           models: list) -> "Rows":
        """Rows of hand meshes (and joints, when known), object poses and the objects' models
        (``ObjectModel``): the hand's pivot is its root joint, else its vertices' mean."""
        f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
        verts = f64(verts)
        joints = None if joints is None else f64(joints)
        return cls(verts, joints, joints[:, 0] if joints is not None else verts.mean(1), f64(obj_rot), f64(obj_trans),
                   np.stack([m.surface_points.mean(0) for m in models]), [m.hash for m in models])

    def moved(self, i: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """(verts, joints, obj_rot, obj_trans) of rows ``i`` moved by ``d`` (K, 6 or 12)."""
        rot, trans, c = self.obj_rot[i], self.obj_trans[i], self.obj_centre[i]
        turn = _rotvec(d[:, 3:6])
        centre = np.einsum("kij,kj->ki", rot, c) + trans
        new_rot = turn @ rot
        new_trans = centre + d[:, :3] - np.einsum("kij,kj->ki", new_rot, c)
        verts, joints = self.verts[i], None if self.joints is None else self.joints[i]
        if d.shape[1] == 12:
            h_turn, p = _rotvec(d[:, 9:12]), self.pivot[i][:, None]
            shift = (p + d[:, None, 6:9])
            verts = np.einsum("kij,kvj->kvi", h_turn, verts - p) + shift
            if joints is not None:
                joints = np.einsum("kij,kvj->kvi", h_turn, joints - p) + shift
        return verts, joints, new_rot, new_trans


def proximity_cm(d: np.ndarray, opts: SearchOptions) -> np.ndarray:
    """The objective's proximity term (cm) of moves ``d`` (..., 6 or 12)."""
    dd = d.reshape(-1, d.shape[-1])
    sq = (dd[:, :3] ** 2).sum(1) + (opts.lever_m ** 2) * (dd[:, 3:6] ** 2).sum(1)
    if dd.shape[1] == 12:
        sq = sq + (dd[:, 6:9] ** 2).sum(1) + (opts.lever_m ** 2) * (dd[:, 9:12] ** 2).sum(1)
    return (opts.proximity_weight * sq / CM ** 2).reshape(d.shape[:-1])


def needs_rest_pose(profile_name: str) -> bool:
    """Whether a profile compiles the hand's rigid parts from its rest pose (``hand_rest_verts``)."""
    return get_profile(profile_name).hand_geometry == HAND_GEOMETRY_RIGID


def stable_flags(results) -> np.ndarray:
    return np.array([r.status == STATUS_OK and bool(r.stable) for r in results])


def sd_cm(results, profile: SimProfile) -> np.ndarray:
    """Each result's SD (cm) as the objective counts it: capped at the profile's free fall, a failed
    simulation at the cap."""
    cap = profile.sd_cap_m
    return np.array([min(r.displacement_m, cap) if r.status == STATUS_OK else cap for r in results]) / CM


# ------------------------------------------------------------------------------------------ the search


class Simulator:
    """Candidates of rows to the labeller, as jobs, reporting each answer to ``progress``."""

    def __init__(self, labels, rows: Rows, topology: HandTopology, progress=None):
        self.labels, self.rows, self.topology, self.progress = labels, rows, topology, progress

    def run(self, i: np.ndarray, d: np.ndarray, profile: SimProfile, tag: str):
        verts, _, rot, trans = self.rows.moved(i, d)
        jobs = [SimJob.of(f"{tag}-row{i[k]}", hand_verts=verts[k], hand=self.topology, obj=self.rows.obj_hash[i[k]],
                          obj_rot=rot[k], obj_trans=trans[k], profile=profile) for k in range(len(i))]
        futures = self.labels.submit_many(jobs)
        if self.progress:
            for f in futures:
                f.add_done_callback(lambda _: self.progress(1))
        return [f.result() for f in futures]


def cem(sim: Simulator, rows_idx: np.ndarray, opts: SearchOptions) -> dict:
    """The cross-entropy search of the rows ``rows_idx`` under the driving profile alone: their best moves
    ``d`` and its stable flags (``drive_stable``), the inputs' own costs (``drive_input_cost``, cm), and the
    ``finalists`` best candidates other than the input (``top_d``, ``top_stable``)."""
    drive = get_profile(opts.profile)
    n, k, dims = len(rows_idx), opts.per_round, opts.dims
    gens = [np.random.default_rng([opts.seed, int(r), 1]) for r in rows_idx]
    mu, sigma = np.zeros((n, dims)), np.tile(opts.sigma0(), (n, 1))
    floor = 0.02 * opts.sigma0()  # the spread never collapses below 2% of the first round's
    best_d, best_cost = np.zeros((n, dims)), np.full(n, np.inf)
    best_stable, input_cost = np.zeros(n, bool), np.full(n, np.nan)
    seen_d, seen_c, seen_s = [], [], []
    for rnd in range(opts.rounds):
        cand = mu[:, None] + sigma[:, None] * np.stack([g.standard_normal((k, dims)) for g in gens])
        if rnd == 0:
            cand[:, 0] = 0.0  # the input itself
        flat_rows = np.repeat(rows_idx, k)
        res = sim.run(flat_rows, cand.reshape(n * k, dims), drive, f"cem{opts.seed}-{rnd}")
        cost = (sd_cm(res, drive) + proximity_cm(cand.reshape(n * k, dims), opts)).reshape(n, k)
        stable = stable_flags(res).reshape(n, k)
        if rnd == 0:
            input_cost = cost[:, 0].copy()
        seen_d.append(cand)
        seen_c.append(np.where(np.arange(k) == 0, np.inf, cost) if rnd == 0 else cost)  # the input: scored apart
        seen_s.append(stable)
        arg = cost.argmin(1)
        better = cost[np.arange(n), arg] < best_cost
        best_cost = np.where(better, cost[np.arange(n), arg], best_cost)
        best_d[better] = cand[np.arange(n), arg][better]
        best_stable[better] = stable[np.arange(n), arg][better]
        # the elite: this round's best candidates and the best seen
        pool_d = np.concatenate([cand, best_d[:, None]], 1)
        pool_c = np.concatenate([cost, best_cost[:, None]], 1)
        el = np.take_along_axis(pool_d, np.argsort(pool_c, 1)[:, :opts.n_elite, None], 1)
        mu, sigma = el.mean(1), np.maximum(el.std(1), floor)
    seen_d, seen_c, seen_s = np.concatenate(seen_d, 1), np.concatenate(seen_c, 1), np.concatenate(seen_s, 1)
    top = np.argsort(seen_c, 1, kind="stable")[:, :opts.finalists]
    return {"d": best_d, "drive_input_cost": input_cost, "drive_stable": best_stable,
            "top_d": np.take_along_axis(seen_d, top[..., None], 1), "top_stable": np.take_along_axis(seen_s, top, 1)}


def search(labels, rows: Rows, topology: HandTopology, opts: SearchOptions, progress=None) -> dict:
    """The search of every row (see the module docstring): per-row arrays of the answer's move ``d``
    (N, 6 or 12: object translation, object rotation vector, then the hand's), its scores under both
    profiles, and the simulations spent."""
    n = len(rows.verts)
    sim = Simulator(labels, rows, topology, progress)
    chunks = [np.arange(a, min(a + opts.chunk, n)) for a in range(0, n, opts.chunk)]
    with ThreadPoolExecutor(opts.parallel_chunks) as ex:
        parts = list(ex.map(lambda c: cem(sim, c, opts), chunks))
    cat = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    top_d, top_stable = cat("top_d"), cat("top_stable")
    # the scoring profile: the input and the finalists, in one submission (the pool spreads it); the
    # finalist of the lowest scored cost is the answer, unless the input scores lower still
    score, f = get_profile(opts.score_profile), opts.finalists
    idx = np.arange(n)
    moves = np.concatenate([np.zeros((n, 1, top_d.shape[2])), top_d], 1)  # (n, 1 + f, dims)
    res = sim.run(np.repeat(idx, 1 + f), moves.reshape(n * (1 + f), -1), score, f"score{opts.seed}")
    cost = (sd_cm(res, score) + proximity_cm(moves.reshape(n * (1 + f), -1), opts)).reshape(n, 1 + f)
    pick = 1 + cost[:, 1:].argmin(1)
    keep_input = cost[idx, pick] > cost[:, 0]
    chosen = np.where(keep_input, 0, pick)
    final = [res[i * (1 + f) + c] for i, c in enumerate(chosen)]
    answer = [res[i * (1 + f) + c] for i, c in enumerate(pick)]
    return {"d": moves[idx, chosen], "before": res[::1 + f], "after": final, "answer_scored": answer,
            "answer_drive_stable": top_stable[idx, pick - 1], "keep_input": keep_input, "cost_before_cm": cost[:, 0],
            "cost_after_cm": cost[idx, chosen], "simulations": np.full(n, opts.rounds * opts.per_round + 1 + f)}


# ------------------------------------------------------------------------------------------ PREDICTIONS in and out


def rows_of(pred: dict, table) -> Rows:
    """The rows of a checked PREDICTIONS dict (trainer/predictions.py), ``table`` its ObjectTable."""
    return Rows.of(pred["hand_verts"], pred.get("joints3d"), pred["obj_rot"], pred["obj_trans"],
                   [table.model_of(n) for n in pred["obj_name"]])


REPORT_KEYS = ("sd_before_m", "stable_before", "sd_after_m", "stable_after", "obj_moved_mm", "obj_turned_deg",
               "hand_moved_mm", "hand_turned_deg", "simulations", "kept_input", "cost_before_cm", "cost_after_cm",
               "drive_stable_after")


def refine_predictions(pred: dict, labels, table, opts: SearchOptions | None = None, progress=None) -> tuple[dict, dict, dict]:
    """(refined predictions, per-sample report, summary) of a checked PREDICTIONS dict, searched through
    ``labels`` (a SimPool, or a CachedLabeller around one). ``table``: the predictions' ObjectTable
    (:func:`trainer.predictions.object_table`). The refined dict is the input's with ``hand_verts``,
    ``joints3d``, ``obj_rot`` and ``obj_trans`` replaced, a PREDICTIONS file of its own."""
    opts = opts or SearchOptions()
    t0 = time.perf_counter()
    from ..predictions import topology as predictions_topology

    topology = predictions_topology(pred)
    for name in (opts.profile, opts.score_profile):
        if needs_rest_pose(name) and topology.rest_verts is None:
            raise ValueError(f"profile {name} moves the hand's parts rigidly from its rest pose: the predictions need "
                             "'hand_rest_verts' (V, 3), or choose deepsimho-v1")
    labels.add_assets(topology, *table.assets())
    rows = rows_of(pred, table)
    s = search(labels, rows, topology, opts, progress)
    n = len(rows.verts)
    verts, joints, rot, trans = rows.moved(np.arange(n), s["d"])
    d = s["d"] if opts.hand else np.concatenate([s["d"], np.zeros((n, 6))], 1)  # the report's hand columns: 0
    out = dict(pred)
    out["hand_verts"], out["obj_rot"], out["obj_trans"] = (verts.astype(pred["hand_verts"].dtype),
                                                           rot.astype(pred["obj_rot"].dtype),
                                                           trans.astype(pred["obj_trans"].dtype))
    if joints is not None:
        out["joints3d"] = joints.astype(pred["joints3d"].dtype)
    score = get_profile(opts.score_profile)
    sd = lambda res: np.array([r.displacement_m if r.status == STATUS_OK else score.sd_cap_m for r in res])  # noqa: E731
    report = {"sd_before_m": sd(s["before"]), "stable_before": stable_flags(s["before"]),
              "sd_after_m": sd(s["after"]), "stable_after": stable_flags(s["after"]), "obj_moved_mm": 1e3 * np.linalg.norm(d[:, :3], axis=1),
              "obj_turned_deg": np.degrees(np.linalg.norm(d[:, 3:6], axis=1)),
              "hand_moved_mm": 1e3 * np.linalg.norm(d[:, 6:9], axis=1),
              "hand_turned_deg": np.degrees(np.linalg.norm(d[:, 9:12], axis=1)), "simulations": s["simulations"],
              "kept_input": s["keep_input"], "cost_before_cm": s["cost_before_cm"], "cost_after_cm": s["cost_after_cm"],
              "drive_stable_after": s["answer_drive_stable"]}
    wall = time.perf_counter() - t0
    answered = ~s["keep_input"]
    disagree = stable_flags(s["answer_scored"]) != report["drive_stable_after"]
    summary = {"n": n, "SR_before_pct": 100 * float(report["stable_before"].mean()),
               "SR_after_pct": 100 * float(report["stable_after"].mean()),
               "SD_before_cm": 100 * float(report["sd_before_m"].mean()),
               "SD_after_cm": 100 * float(report["sd_after_m"].mean()),
               "gained": int((~report["stable_before"] & report["stable_after"]).sum()),
               "lost": int((report["stable_before"] & ~report["stable_after"]).sum()),
               "kept_input": int(s["keep_input"].sum()),
               "obj_moved_mm": float(report["obj_moved_mm"].mean()), "obj_turned_deg": float(report["obj_turned_deg"].mean()),
               "hand_moved_mm": float(report["hand_moved_mm"].mean()),
               "hand_turned_deg": float(report["hand_turned_deg"].mean()),
               "simulations_per_sample": float(report["simulations"].mean()), "wall_s": wall, "s_per_sample": wall / n,
               "profiles_disagree_pct": 100 * float(disagree.mean()),
               "profiles_disagree_on_moved_pct": 100 * float(disagree[answered].mean()) if answered.any() else 0.0,
               "options": asdict(opts)}
    return out, report, summary


def format_summary(s: dict) -> str:
    """The summary as a few lines for a terminal."""
    return (f"{s['n']} predictions: SR {s['SR_before_pct']:.1f}% -> {s['SR_after_pct']:.1f}% ({s['gained']} gained, "
            f"{s['lost']} lost), SD {s['SD_before_cm']:.2f} -> {s['SD_after_cm']:.2f} cm; object moved "
            f"{s['obj_moved_mm']:.1f} mm and turned {s['obj_turned_deg']:.1f} deg on average"
            + (f", hand {s['hand_moved_mm']:.1f} mm and {s['hand_turned_deg']:.1f} deg" if s["options"]["hand"] else "")
            + f"; {s['kept_input']} inputs kept as they were\n"
            f"{s['simulations_per_sample']:.0f} simulations per sample ({s['options']['profile']} driving, "
            f"{s['options']['score_profile']} scoring; they disagree on {s['profiles_disagree_pct']:.1f}% of the answers), "
            f"{s['wall_s']:.1f} s in all, {s['s_per_sample']:.3f} s per sample")
