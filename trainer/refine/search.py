"""Physics refinement straight from the simulator: for every prediction, a search over what the
prediction may have wrong (the object's 6-D pose; optionally the hand's root translation and global
rotation, and each finger's curl through the hand model) that asks the simulator itself.

The objective of a candidate, in centimetres (docs/refine.md):

    cost = SD + proximity_weight * (|dt_obj|^2 + (lever * |dr_obj|)^2 + |dt_hand|^2 + (lever * |dr_hand|)^2) / 1 cm
              + finger_weight * mean over the 21 keypoints of |dj|^2 / 1 cm

SD the simulated displacement (a failed simulation counts as the profile's free fall, a larger SD is capped
there), dt a move of the object's centre or of the hand's root, dr the angle turned about it (radians),
``lever`` the radius at which a turn counts as the arc it sweeps (5 cm by default), dj what the finger
curls move each keypoint, all in cm. With the weights at 1 a 1 cm move costs as much as 1 cm of SD, a 3 mm
move 0.09 cm: small moves are nearly free, large ones only pay where they stop a fall.

``budget`` counts every simulation of a sample under both profiles: the scoring profile's of the input
and of the ``finalists`` (4; 2 below a budget of 16), and the driving profile's of the search, in
``rounds`` (one round below 128 driving simulations: at 16 to 64 simulations, rounds that narrow the search
found fewer stable answers than one wide round, whose finalists differ more; else up to 4 of at least 16). The search is the cross-entropy method: each round's candidates are Gaussian about the
elite mean (the first round's about the input); the elite of a round is drawn from its candidates and the
best one seen so far. With a surrogate (``screen``), every round draws ``screen`` candidates (128), the
surrogate scores them all in batched forwards (its predicted SD plus the proximity cost), and only the
best are simulated: the simulator's answers alone steer the next round and choose the finalists, so the
surrogate's errors cost candidates, never a wrong answer. The scoring profile (the exact one by default)
then simulates the input and the finalists; the finalist of the lowest scored cost is the answer, and where
even it scores worse on the objective than the input, the input is kept: no output is worse than its input
under the profile that reports the result.

Every sample's candidates come from its own generator (the seed and its row), so the result does not
depend on how the rows are split into chunks or how many workers answer. Moves are in the camera frame:
the object turns about its centre (the mean of its surface samples), the hand about its root joint
(``joints3d[:, 0]``; the mean of its vertices when the file has no joints); finger curls go through the
hand model (trainer/refine/fingers.py).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from protocol import STATUS_OK, HandTopology, SimJob, SimProfile, get_profile
from protocol.profile import HAND_GEOMETRY_RIGID

CM = 0.01  # metres in a centimetre: the objective's unit
MOVES = ("object", "object+root", "object+fingers", "object+root+fingers")  # what a search may move
N_FINGER_DIMS = 5  # one curl per finger (trainer/refine/fingers.py)
SMALL_BUDGET = 16  # below it, 2 finalists instead of 4
SCREEN_BY = ("sd", "stable")
UNSTABLE_COST_CM = 2.0  # screen_by="stable": what a candidate predicted unstable is expected to cost (the noisy inputs' median SD)
ONE_ROUND_BELOW = 128  # driving simulations under which the search is one round (docs/refine.md: rounds lost at 16-64)


@dataclass(frozen=True)
class Layout:
    """Where each part of a move sits in its vector: the object's translation and rotation vector (0:6),
    then the hand root's (6:12) when the root moves, then the five finger curls when the fingers move."""

    root: bool = False
    fingers: bool = False

    @classmethod
    def of(cls, moves: str) -> "Layout":
        if moves not in MOVES:
            raise ValueError(f"search: moves must be one of {', '.join(MOVES)}, got {moves!r}")
        return cls("root" in moves, "fingers" in moves)

    @property
    def dims(self) -> int:
        return 6 + 6 * self.root + N_FINGER_DIMS * self.fingers

    def curl(self, d: np.ndarray) -> np.ndarray | None:
        return d[:, self.dims - N_FINGER_DIMS:] if self.fingers else None


@dataclass(frozen=True)
class SearchOptions:
    """How the search runs (docs/refine.md). Lengths in metres, angles in radians."""

    budget: int = 128  # simulations per sample in all: the input's score, the search's, the finalists'
    moves: str = "object"  # one of MOVES
    rounds: int | None = None  # None: one round below ONE_ROUND_BELOW driving simulations, else up to 4 of >= 16
    elite: int | None = None  # candidates the next round's mean and spread come from (None: 3/16 of a round's, >= 2)
    finalists: int | None = None  # the driving profile's best the scoring profile simulates (None: 4; 2 below 16)
    proximity_weight: float = 1.0  # SD centimetres per centimetre squared of move (see the module docstring)
    finger_weight: float = 2.0  # SD centimetres per cm^2 of the mean squared keypoint move the fingers make
    lever_m: float = 0.05
    obj_trans_sigma_m: float = 0.003  # the first round's spread
    obj_rot_sigma_rad: float = 0.05
    hand_trans_sigma_m: float = 0.003
    hand_rot_sigma_rad: float = 0.03
    finger_sigma_rad: float = 0.05  # a 0.05 rad curl moves a fingertip about 7 mm
    screen: int = 128  # with a surrogate: candidates it scores per round, of which the best are simulated
    screen_spread: float = 1.0  # with a surrogate: the screened candidates' spread, times the round's
    screen_by: str = "sd"  # with a surrogate: rank by its SD head ("sd") or by its class head ("stable")
    profile: str = "deepsimho-v1-fast"  # drives the search
    score_profile: str = "deepsimho-v1"  # scores the input and the answer
    seed: int = 0
    chunk: int = 32  # rows searched together: each round's candidates of a chunk go out in one submission
    parallel_chunks: int = 2  # chunks in flight, so that the workers do not wait at the end of a round

    def __post_init__(self):
        Layout.of(self.moves)
        if self.screen_by not in SCREEN_BY:
            raise ValueError(f"search: screen_by must be one of {', '.join(SCREEN_BY)}, got {self.screen_by!r}")
        for name in ("budget", "chunk", "parallel_chunks", "screen"):
            if getattr(self, name) < 1:
                raise ValueError(f"search: {name} must be at least 1, got {getattr(self, name)}")
        for name in ("rounds", "finalists", "elite"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"search: {name} must be at least 1, got {getattr(self, name)}")
        if self.drive < self.n_rounds:
            raise ValueError(f"search: a budget of {self.budget} simulations cannot fill {self.n_rounds} round(s) "
                             f"beside the input's score and {self.n_finalists} finalists")
        if self.n_rounds > 1 and self.n_elite >= min(self.round_sizes):
            raise ValueError(f"search: elite ({self.n_elite}) must be fewer than the candidates per round "
                             f"({min(self.round_sizes)})")
        for name in ("proximity_weight", "finger_weight", "screen_spread", "lever_m", "obj_trans_sigma_m", "obj_rot_sigma_rad",
                     "hand_trans_sigma_m", "hand_rot_sigma_rad", "finger_sigma_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"search: {name} must be a finite number >= 0, got {v}")
        for name in ("profile", "score_profile"):
            get_profile(getattr(self, name))  # KeyError naming the known profiles

    @property
    def layout(self) -> Layout:
        return Layout.of(self.moves)

    @property
    def n_finalists(self) -> int:
        return self.finalists if self.finalists is not None else (4 if self.budget >= SMALL_BUDGET else 2)

    @property
    def drive(self) -> int:
        """Simulations per sample under the driving profile."""
        return self.budget - 1 - self.n_finalists

    @property
    def n_rounds(self) -> int:
        if self.rounds is not None:
            return self.rounds
        return 1 if self.drive < ONE_ROUND_BELOW else min(4, self.drive // 16)

    @property
    def round_sizes(self) -> list[int]:
        r = max(1, self.n_rounds)
        return [self.drive // r + (1 if k < self.drive % r else 0) for k in range(r)]

    @property
    def n_elite(self) -> int:
        return self.elite if self.elite is not None else max(2, round(3 * min(self.round_sizes) / 16))

    @property
    def dims(self) -> int:
        return self.layout.dims

    def sigma0(self) -> np.ndarray:
        lay = self.layout
        s = [self.obj_trans_sigma_m] * 3 + [self.obj_rot_sigma_rad] * 3
        if lay.root:
            s += [self.hand_trans_sigma_m] * 3 + [self.hand_rot_sigma_rad] * 3
        if lay.fingers:
            s += [self.finger_sigma_rad] * N_FINGER_DIMS
        return np.array(s)


# ------------------------------------------------------------------------------------------ moves


def _rotvec(r: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(*r.shape[:-1], 3, 3)


@dataclass
class Moved:
    """Rows after a move: the hand's vertices, joints (None where unknown) and root, the object's pose, and
    the mean squared keypoint move the fingers made (cm^2; 0 without finger moves)."""

    verts: np.ndarray  # (K, V, 3)
    joints: np.ndarray | None  # (K, 21, 3)
    root: np.ndarray  # (K, 3)
    obj_rot: np.ndarray  # (K, 3, 3)
    obj_trans: np.ndarray  # (K, 3)
    fingers_sq_cm2: np.ndarray  # (K,)

    def take(self, idx: np.ndarray) -> "Moved":
        return Moved(self.verts[idx], None if self.joints is None else self.joints[idx], self.root[idx],
                     self.obj_rot[idx], self.obj_trans[idx], self.fingers_sq_cm2[idx])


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
    obj_index: np.ndarray | None = None  # (N,) into the object table (what a surrogate reads)
    articulation: object | None = None  # fingers.Articulation: what finger moves go through

    @classmethod
    def of(cls, verts: np.ndarray, joints: np.ndarray | None, obj_rot: np.ndarray, obj_trans: np.ndarray,
           models: list, obj_index: np.ndarray | None = None, articulation=None) -> "Rows":
        """Rows of hand meshes (and joints, when known), object poses and the objects' models
        (``ObjectModel``): the hand's pivot is its root joint, else its vertices' mean."""
        f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
        verts = f64(verts)
        joints = None if joints is None else f64(joints)
        return cls(verts, joints, joints[:, 0] if joints is not None else verts.mean(1), f64(obj_rot), f64(obj_trans),
                   np.stack([m.surface_points.mean(0) for m in models]), [m.hash for m in models],
                   None if obj_index is None else np.asarray(obj_index), articulation)

    def move(self, i: np.ndarray, d: np.ndarray, layout: Layout) -> Moved:
        """Rows ``i`` moved by ``d`` (K, layout.dims): the fingers curled through the hand model first, then
        the hand turned and shifted rigidly about its root, and the object about its centre."""
        rot, trans, c = self.obj_rot[i], self.obj_trans[i], self.obj_centre[i]
        turn = _rotvec(d[:, 3:6])
        centre = np.einsum("kij,kj->ki", rot, c) + trans
        new_rot = turn @ rot
        new_trans = centre + d[:, :3] - np.einsum("kij,kj->ki", new_rot, c)
        verts, joints, root = self.verts[i], None if self.joints is None else self.joints[i], self.pivot[i]
        fingers_sq = np.zeros(len(i))
        curl = layout.curl(d)
        if curl is not None and np.any(curl):
            if self.articulation is None:
                raise ValueError("finger moves need the hand's articulation (fingers.articulation_of)")
            dv, dj = self.articulation.displacement(i, curl)
            verts = verts + dv
            if joints is not None:
                joints = joints + dj
            fingers_sq = (dj ** 2).sum(-1).mean(-1) / CM ** 2
        if layout.root:
            h_turn, p = _rotvec(d[:, 9:12]), self.pivot[i][:, None]
            shift = p + d[:, None, 6:9]
            verts = np.einsum("kij,kvj->kvi", h_turn, verts - p) + shift
            if joints is not None:
                joints = np.einsum("kij,kvj->kvi", h_turn, joints - p) + shift
            root = shift[:, 0]
        return Moved(verts, joints, root, new_rot, new_trans, fingers_sq)

    def moved(self, i: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """(verts, joints, obj_rot, obj_trans) of rows ``i`` moved rigidly by ``d`` (K, 6: the object; or
        K, 12: the object and the hand's root)."""
        m = self.move(i, d, Layout(root=d.shape[1] == 12))
        return m.verts, m.joints, m.obj_rot, m.obj_trans


def proximity_cm(d: np.ndarray, opts: SearchOptions, fingers_sq_cm2: np.ndarray | None = None) -> np.ndarray:
    """The objective's proximity term (cm) of moves ``d`` (..., layout.dims): the rigid moves' squared
    lengths, and ``finger_weight`` times the fingers' mean squared keypoint move (``fingers_sq_cm2``)."""
    dd = d.reshape(-1, d.shape[-1])
    sq = (dd[:, :3] ** 2).sum(1) + (opts.lever_m ** 2) * (dd[:, 3:6] ** 2).sum(1)
    if opts.layout.root:
        sq = sq + (dd[:, 6:9] ** 2).sum(1) + (opts.lever_m ** 2) * (dd[:, 9:12] ** 2).sum(1)
    out = opts.proximity_weight * sq / CM ** 2
    if fingers_sq_cm2 is not None:
        out = out + opts.finger_weight * np.asarray(fingers_sq_cm2).reshape(-1)
    return out.reshape(d.shape[:-1])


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

    def run_moved(self, i: np.ndarray, m: Moved, profile: SimProfile, tag: str):
        jobs = [SimJob.of(f"{tag}-row{i[k]}", hand_verts=m.verts[k], hand=self.topology, obj=self.rows.obj_hash[i[k]],
                          obj_rot=m.obj_rot[k], obj_trans=m.obj_trans[k], profile=profile) for k in range(len(i))]
        futures = self.labels.submit_many(jobs)
        if self.progress:
            for f in futures:
                f.add_done_callback(lambda _: self.progress(1))
        return [f.result() for f in futures]

    def run(self, i: np.ndarray, d: np.ndarray, profile: SimProfile, tag: str, layout: Layout | None = None):
        return self.run_moved(i, self.rows.move(i, d, layout or Layout(root=d.shape[1] == 12)), profile, tag)


@dataclass
class Screen:
    """A surrogate scoring candidates before any is simulated: its predicted SD (cm, capped at the driving
    profile's free fall) of moved rows. Counts what it scored and the seconds it took."""

    surrogate: object  # trainer.deepsim.surrogates.Surrogate
    features: object  # its NearFieldFeatures for the rows' objects
    obj_index: np.ndarray  # (N,) the rows' objects in the features' table
    cap_cm: float
    scored: int = 0
    seconds: float = 0.0
    _lock: object = field(default_factory=threading.Lock)

    def score(self, i: np.ndarray, m: Moved, by: str = "sd") -> tuple[np.ndarray, np.ndarray]:
        """(the SD head's prediction, the guess the candidates are ranked by), cm, of each moved row: the
        guess is the SD head's, or with ``by="stable"`` UNSTABLE_COST_CM times the class head's probability
        of "unstable"."""
        t0 = time.perf_counter()
        sd, logit = self.surrogate.predict(self.features, m.verts, m.root, m.obj_rot, m.obj_trans, self.obj_index[i])
        with self._lock:
            self.scored += len(i)
            self.seconds += time.perf_counter() - t0
        sd = np.minimum(sd / CM, self.cap_cm)
        return sd, (UNSTABLE_COST_CM / (1.0 + np.exp(np.clip(logit, -50, 50))) if by == "stable" else sd)


def cem(sim: Simulator, rows_idx: np.ndarray, opts: SearchOptions, screen: Screen | None = None,
        sizes: list[int] | None = None, include_input: bool = False) -> dict:
    """The cross-entropy search of the rows ``rows_idx`` under the driving profile alone, in rounds of
    ``sizes`` simulations per row (default: the options' round sizes). With a ``screen``, each round draws
    ``opts.screen`` candidates (at least the round's size), the surrogate scores them (predicted SD + the
    proximity cost) and only the best are simulated; the simulated costs alone steer the next round.
    ``include_input``: the first candidate of the first round is the input itself. Returns the best moves
    ``d`` and their stable flags (``drive_stable``), the input's own cost when simulated
    (``drive_input_cost``, cm, else NaN), the ``finalists`` best simulated candidates (``top_d``,
    ``top_stable``), and, with a screen, what it predicted for the candidates simulated (``screen_sd_cm``,
    ``sim_sd_cm``)."""
    drive, lay = get_profile(opts.profile), opts.layout
    sizes = sizes or opts.round_sizes
    n, dims = len(rows_idx), opts.dims
    gens = [np.random.default_rng([opts.seed, int(r), 1]) for r in rows_idx]
    mu, sigma = np.zeros((n, dims)), np.tile(opts.sigma0(), (n, 1))
    floor = 0.02 * opts.sigma0()  # the spread never collapses below 2% of the first round's
    best_d, best_cost = np.zeros((n, dims)), np.full(n, np.inf)
    best_stable, input_cost = np.zeros(n, bool), np.full(n, np.nan)
    seen_d, seen_c, seen_s, predicted, simulated = [], [], [], [], []
    for rnd, k in enumerate(sizes):
        m, spread = (max(opts.screen, k), opts.screen_spread) if screen is not None else (k, 1.0)
        cand = mu[:, None] + spread * sigma[:, None] * np.stack([g.standard_normal((m, dims)) for g in gens])
        if rnd == 0 and include_input:
            cand[:, 0] = 0.0  # the input itself
        if screen is not None:
            flat = np.repeat(rows_idx, m)
            mv = sim.rows.move(flat, cand.reshape(n * m, dims), lay)
            guess_sd, guess = (x.reshape(n, m) for x in screen.score(flat, mv, opts.screen_by))
            guess = guess + proximity_cm(cand.reshape(n * m, dims), opts, mv.fingers_sq_cm2).reshape(n, m)
            if rnd == 0 and include_input:
                guess[:, 0] = -np.inf  # the input is always simulated
            pick = np.argsort(guess, 1, kind="stable")[:, :k]
            cand = np.take_along_axis(cand, pick[..., None], 1)
            predicted.append(np.take_along_axis(guess_sd, pick, 1).reshape(-1))
            mv = mv.take((np.arange(n)[:, None] * m + pick).reshape(-1))  # the picked rows, already moved
        else:
            mv = sim.rows.move(np.repeat(rows_idx, k), cand.reshape(n * k, dims), lay)
        flat = np.repeat(rows_idx, k)
        res = sim.run_moved(flat, mv, drive, f"cem{opts.seed}-{rnd}")
        sdc = sd_cm(res, drive)
        if screen is not None:
            simulated.append(sdc)
        cost = (sdc + proximity_cm(cand.reshape(n * k, dims), opts, mv.fingers_sq_cm2)).reshape(n, k)
        stable = stable_flags(res).reshape(n, k)
        if rnd == 0 and include_input:
            input_cost = cost[:, 0].copy()
        seen_d.append(cand)
        seen_c.append(np.where(np.arange(k) == 0, np.inf, cost) if rnd == 0 and include_input else cost)
        seen_s.append(stable)
        arg = cost.argmin(1)
        better = cost[np.arange(n), arg] < best_cost
        best_cost = np.where(better, cost[np.arange(n), arg], best_cost)
        best_d[better] = cand[np.arange(n), arg][better]
        best_stable[better] = stable[np.arange(n), arg][better]
        # the elite: this round's best candidates and the best seen
        pool_d = np.concatenate([cand, best_d[:, None]], 1)
        pool_c = np.concatenate([cost, best_cost[:, None]], 1)
        el = np.take_along_axis(pool_d, np.argsort(pool_c, 1)[:, :min(opts.n_elite, pool_c.shape[1]), None], 1)
        mu, sigma = el.mean(1), np.maximum(el.std(1), floor)
    seen_d, seen_c, seen_s = np.concatenate(seen_d, 1), np.concatenate(seen_c, 1), np.concatenate(seen_s, 1)
    top = np.argsort(seen_c, 1, kind="stable")[:, :opts.n_finalists]
    out = {"d": best_d, "drive_input_cost": input_cost, "drive_stable": best_stable,
           "top_d": np.take_along_axis(seen_d, top[..., None], 1), "top_stable": np.take_along_axis(seen_s, top, 1)}
    if screen is not None:
        out["screen_sd_cm"], out["sim_sd_cm"] = np.concatenate(predicted), np.concatenate(simulated)
    return out


def search(labels, rows: Rows, topology: HandTopology, opts: SearchOptions, progress=None,
           screen: Screen | None = None) -> dict:
    """The search of every row (see the module docstring): per-row arrays of the answer's move ``d``
    (N, layout.dims), its scores under both profiles, and the simulations spent."""
    n, lay = len(rows.verts), opts.layout
    sim = Simulator(labels, rows, topology, progress)
    chunks = [np.arange(a, min(a + opts.chunk, n)) for a in range(0, n, opts.chunk)]
    with ThreadPoolExecutor(opts.parallel_chunks) as ex:
        parts = list(ex.map(lambda c: cem(sim, c, opts, screen), chunks))
    cat = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    top_d, top_stable = cat("top_d"), cat("top_stable")
    # the scoring profile: the input and the finalists, in one submission (the pool spreads it); the
    # finalist of the lowest scored cost is the answer, unless the input scores lower still
    score, f = get_profile(opts.score_profile), top_d.shape[1]
    idx = np.arange(n)
    moves = np.concatenate([np.zeros((n, 1, top_d.shape[2])), top_d], 1)  # (n, 1 + f, dims)
    flat = np.repeat(idx, 1 + f)
    mv = rows.move(flat, moves.reshape(n * (1 + f), -1), lay)
    res = sim.run_moved(flat, mv, score, f"score{opts.seed}")
    cost = (sd_cm(res, score) + proximity_cm(moves.reshape(n * (1 + f), -1), opts, mv.fingers_sq_cm2)).reshape(n, 1 + f)
    pick = 1 + cost[:, 1:].argmin(1)
    keep_input = cost[idx, pick] > cost[:, 0]
    chosen = np.where(keep_input, 0, pick)
    final = [res[i * (1 + f) + c] for i, c in enumerate(chosen)]
    answer = [res[i * (1 + f) + c] for i, c in enumerate(pick)]
    out = {"d": moves[idx, chosen], "before": res[::1 + f], "after": final, "answer_scored": answer,
           "answer_drive_stable": top_stable[idx, pick - 1], "keep_input": keep_input, "cost_before_cm": cost[:, 0],
           "cost_after_cm": cost[idx, chosen], "simulations": np.full(n, sum(opts.round_sizes) + 1 + f)}
    if screen is not None:
        out["screen_sd_cm"], out["sim_sd_cm"] = cat("screen_sd_cm"), cat("sim_sd_cm")
    return out


# ------------------------------------------------------------------------------------------ PREDICTIONS in and out


def rows_of(pred: dict, table, articulation=None) -> Rows:
    """The rows of a checked PREDICTIONS dict (trainer/predictions.py), ``table`` its ObjectTable."""
    return Rows.of(pred["hand_verts"], pred.get("joints3d"), pred["obj_rot"], pred["obj_trans"],
                   [table.model_of(n) for n in pred["obj_name"]], np.array([table.index[str(n)] for n in pred["obj_name"]]),
                   articulation)


REPORT_KEYS = ("sd_before_m", "stable_before", "sd_after_m", "stable_after", "obj_moved_mm", "obj_turned_deg",
               "hand_moved_mm", "hand_turned_deg", "fingers_curl_deg", "joints_moved_mm", "simulations", "kept_input",
               "cost_before_cm", "cost_after_cm", "drive_stable_after")


@dataclass
class RefineResult:
    """What :func:`refine_predictions` returns: the refined PREDICTIONS dict (the input's, with the moved
    arrays replaced), the per-sample report (``REPORT_KEYS``, arrays of N) and the summary (JSON-ready)."""

    predictions: dict
    report: dict
    summary: dict


def hand_for_fingers(pred: dict, hand=None, mano_dir=None):
    """The hand model that finger moves go through: ``hand`` if given, else the one the file names
    (``hand_model``: procedural, or mano from ``mano_dir``), else the procedural hand when the file's
    topology is its. ValueError (one line) when none fits."""
    from ..hand import load_hand

    if hand is None:
        name = str(pred["hand_model"]) if "hand_model" in pred else None
        if name is None or name == "procedural":
            hand = load_hand("procedural")
            if name is None and (len(pred["hand_parts"]) != hand.n_verts
                                 or not np.array_equal(pred["hand_faces"], hand.faces.numpy())):
                raise ValueError("moving the fingers needs the hand model: the predictions have no 'hand_model' and "
                                 "their topology is not the procedural hand's (add 'hand_model', 'hand_pose', "
                                 "'hand_betas', 'hand_trans')")
        elif name.startswith("mano"):
            hand = load_hand("mano", mano_dir, side="left" if name.endswith("left") else "right")
        else:
            raise ValueError(f"'hand_model' {name!r}: unknown hand model (procedural, mano-right, mano-left)")
    if hand.n_verts != len(pred["hand_parts"]):
        raise ValueError(f"the {hand.name} hand has {hand.n_verts} vertices, the predictions {len(pred['hand_parts'])}")
    return hand


def make_screen(surrogate, pred: dict, table, topology: HandTopology, opts: SearchOptions) -> Screen:
    """The surrogate (a name, a file or a loaded Surrogate) as a Screen of these predictions' candidates,
    after checking it was trained for this hand and the driving profile (SurrogateError otherwise)."""
    from ..deepsim.surrogates import Surrogate, load_surrogate

    s = surrogate if isinstance(surrogate, Surrogate) else load_surrogate(surrogate)
    s.check(topology.faces, topology.parts, opts.profile)
    features = s.features(table, topology.faces, topology.n_verts)
    return Screen(s, features, np.array([table.index[str(n)] for n in pred["obj_name"]]),
                  get_profile(opts.profile).sd_cap_m / CM)


def _moved_parameters(pred: dict, art, d: np.ndarray, layout: Layout) -> dict:
    """The hand's parameters after the answer's moves (the curls, then the root's turn and shift about the
    pivot), for a file that carries them: the model's mesh of the new parameters is the old one moved."""
    import torch

    n = len(d)
    i = np.arange(n)
    pose = art.pose.copy()
    curl = layout.curl(d)
    if curl is not None:
        pose = art.curled(i, curl).numpy()
    trans = art.trans.copy()
    if layout.root:
        turn = _rotvec(d[:, 9:12])
        pose[:, 0] = Rotation.from_matrix(turn @ _rotvec(pose[:, 0])).as_rotvec()
        with torch.no_grad():  # the model's root joint before its translation
            j0 = art.hand(torch.zeros(n, 48), torch.as_tensor(art.betas, dtype=torch.float32)).joints16[:, 0].double().numpy()
        p = np.asarray(pred["joints3d"][:, 0] if "joints3d" in pred else pred["hand_verts"].mean(1), np.float64)
        trans = np.einsum("kij,kj->ki", turn, j0 + trans - p) + p + d[:, 6:9] - j0
    return {"hand_pose": pose.astype(pred["hand_pose"].dtype).reshape(pred["hand_pose"].shape),
            "hand_trans": trans.astype(pred["hand_trans"].dtype)}


def refine_predictions(pred: dict, labels, table, opts: SearchOptions | None = None, progress=None, *,
                       surrogate=None, hand=None, mano_dir=None) -> RefineResult:
    """The refined predictions, per-sample report and summary of a checked PREDICTIONS dict, searched
    through ``labels``: a :class:`~trainer.service.LabelService`, a SimPool or a CachedLabeller around one.
    ``table``: the predictions' ObjectTable (:func:`trainer.predictions.object_table`). ``surrogate``: a
    DeepSim surrogate that screens the candidates (``"default"``, a checkpoint file, or a loaded
    :class:`~trainer.deepsim.surrogates.Surrogate`); None searches without one. ``hand``: the hand model finger
    moves go through (default: :func:`hand_for_fingers`). The refined dict is the input's with
    ``hand_verts``, ``joints3d``, ``obj_rot``, ``obj_trans`` (and, where the file has them, ``hand_pose``
    and ``hand_trans``) replaced: a PREDICTIONS file of its own."""
    opts = opts or SearchOptions()
    labels = getattr(labels, "labeller", labels)  # a LabelService: its pool behind its label cache
    t0 = time.perf_counter()
    from ..predictions import topology as predictions_topology

    topology = predictions_topology(pred)
    for name in (opts.profile, opts.score_profile):
        if needs_rest_pose(name) and topology.rest_verts is None:
            raise ValueError(f"profile {name} moves the hand's parts rigidly from its rest pose: the predictions need "
                             "'hand_rest_verts' (V, 3), or choose deepsimho-v1")
    lay = opts.layout
    art = None
    if lay.fingers:
        from .fingers import articulation_of

        art = articulation_of(pred, hand_for_fingers(pred, hand, mano_dir))
    screen = make_screen(surrogate, pred, table, topology, opts) if surrogate is not None else None
    labels.add_assets(topology, *table.assets())
    rows = rows_of(pred, table, art)
    s = search(labels, rows, topology, opts, progress, screen)
    n = len(rows.verts)
    m = rows.move(np.arange(n), s["d"], lay)
    out = dict(pred)
    out["hand_verts"], out["obj_rot"], out["obj_trans"] = (m.verts.astype(pred["hand_verts"].dtype),
                                                           m.obj_rot.astype(pred["obj_rot"].dtype),
                                                           m.obj_trans.astype(pred["obj_trans"].dtype))
    if m.joints is not None:
        out["joints3d"] = m.joints.astype(pred["joints3d"].dtype)
    if "hand_pose" in pred and (lay.fingers or lay.root):  # the file's parameters follow the hand's moves
        from .fingers import articulation_of

        out.update(_moved_parameters(pred, art or articulation_of(pred, hand_for_fingers(pred, hand, mano_dir)),
                                     s["d"], lay))
    d = s["d"]
    rigid = d[:, :12] if lay.root else np.concatenate([d[:, :6], np.zeros((n, 6))], 1)  # the hand's columns: 0
    curl = lay.curl(d) if lay.fingers else np.zeros((n, N_FINGER_DIMS))
    joints_moved = (np.zeros(n) if art is None or not np.any(curl)
                    else 1e3 * np.linalg.norm(art.displacement(np.arange(n), curl)[1], axis=-1).mean(1))
    score = get_profile(opts.score_profile)
    sd = lambda res: np.array([r.displacement_m if r.status == STATUS_OK else score.sd_cap_m for r in res])  # noqa: E731
    report = {"sd_before_m": sd(s["before"]), "stable_before": stable_flags(s["before"]),
              "sd_after_m": sd(s["after"]), "stable_after": stable_flags(s["after"]),
              "obj_moved_mm": 1e3 * np.linalg.norm(rigid[:, :3], axis=1),
              "obj_turned_deg": np.degrees(np.linalg.norm(rigid[:, 3:6], axis=1)),
              "hand_moved_mm": 1e3 * np.linalg.norm(rigid[:, 6:9], axis=1),
              "hand_turned_deg": np.degrees(np.linalg.norm(rigid[:, 9:12], axis=1)),
              "fingers_curl_deg": np.degrees(np.abs(curl).mean(1)), "joints_moved_mm": joints_moved,
              "simulations": s["simulations"], "kept_input": s["keep_input"], "cost_before_cm": s["cost_before_cm"],
              "cost_after_cm": s["cost_after_cm"], "drive_stable_after": s["answer_drive_stable"]}
    wall = time.perf_counter() - t0
    answered = ~s["keep_input"]
    disagree = stable_flags(s["answer_scored"]) != report["drive_stable_after"]
    mean = lambda k: float(report[k].mean())  # noqa: E731
    summary = {"n": n, "SR_before_pct": 100 * mean("stable_before"), "SR_after_pct": 100 * mean("stable_after"),
               "SD_before_cm": 100 * mean("sd_before_m"), "SD_after_cm": 100 * mean("sd_after_m"),
               "gained": int((~report["stable_before"] & report["stable_after"]).sum()),
               "lost": int((report["stable_before"] & ~report["stable_after"]).sum()),
               "kept_input": int(s["keep_input"].sum()),
               **{k: mean(k) for k in ("obj_moved_mm", "obj_turned_deg", "hand_moved_mm", "hand_turned_deg",
                                       "fingers_curl_deg", "joints_moved_mm")},
               "fit_error_mm": None if art is None else float(art.fit_error_mm.mean()),
               "simulations_per_sample": mean("simulations"), "wall_s": wall, "s_per_sample": wall / n,
               "profiles_disagree_pct": 100 * float(disagree.mean()),
               "profiles_disagree_on_moved_pct": 100 * float(disagree[answered].mean()) if answered.any() else 0.0,
               "surrogate": None, "options": asdict(opts)}
    if screen is not None:
        p, q = np.minimum(s["screen_sd_cm"], 20.0), np.minimum(s["sim_sd_cm"], 20.0)  # cm, clamped as DeepSim's AE
        thr = 100 * get_profile(opts.profile).stable_threshold_m
        summary["surrogate"] = {"name": screen.surrogate.name, "screened_per_sample": screen.scored / n,
                                "s_per_sample": screen.seconds / n, "simulated": int(len(q)),
                                "AE_mm": 10 * float(np.abs(p - q).mean()),
                                "simulated_stable_pct": 100 * float((q < thr).mean()),
                                "predicted_stable_pct": 100 * float((p < thr).mean())}
    return RefineResult(out, report, summary)


def format_summary(s: dict) -> str:
    """The summary as a few lines for a terminal."""
    moves = s["options"]["moves"]
    sur = s.get("surrogate")
    return (f"{s['n']} predictions: SR {s['SR_before_pct']:.1f}% -> {s['SR_after_pct']:.1f}% ({s['gained']} gained, "
            f"{s['lost']} lost), SD {s['SD_before_cm']:.2f} -> {s['SD_after_cm']:.2f} cm; object moved "
            f"{s['obj_moved_mm']:.1f} mm and turned {s['obj_turned_deg']:.1f} deg on average"
            + (f", hand {s['hand_moved_mm']:.1f} mm and {s['hand_turned_deg']:.1f} deg" if "root" in moves else "")
            + (f", fingers curled {s['fingers_curl_deg']:.1f} deg (joints moved {s['joints_moved_mm']:.1f} mm)"
               if "fingers" in moves else "")
            + f"; {s['kept_input']} inputs kept as they were\n"
            f"{s['simulations_per_sample']:.0f} simulations per sample ({s['options']['profile']} driving, "
            f"{s['options']['score_profile']} scoring; they disagree on {s['profiles_disagree_pct']:.1f}% of the answers)"
            + (f"; surrogate {sur['name']} screened {sur['screened_per_sample']:.0f} candidates per sample "
               f"({sur['s_per_sample']:.3f} s), AE {sur['AE_mm']:.1f} mm on those simulated" if sur else "")
            + f"; {s['wall_s']:.1f} s in all, {s['s_per_sample']:.3f} s per sample")


def save_refined(result: RefineResult, out, report_csv=None, report_json=None) -> None:
    """The refined predictions as a PREDICTIONS file (``out``, with the report as ``refine_*`` arrays), the
    report as CSV (default: beside it, .csv) and the summary as JSON (.json)."""
    import csv
    import json
    from pathlib import Path

    out = Path(out)
    report_csv = Path(report_csv) if report_csv else out.with_suffix(".csv")
    report_json = Path(report_json) if report_json else report_csv.with_suffix(".json")
    rep, names = result.report, result.predictions["obj_name"]
    np.savez(out, **result.predictions, **{f"refine_{k}": rep[k] for k in REPORT_KEYS})
    with open(report_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "obj_name", *REPORT_KEYS])
        for i in range(len(names)):
            w.writerow([i, names[i], *(_cell(rep[k][i]) for k in REPORT_KEYS)])
    report_json.write_text(json.dumps(result.summary, indent=2, default=float) + "\n")


def _cell(v):
    if isinstance(v, (bool, np.bool_, int, np.integer)):
        return int(v)
    return f"{float(v):.6g}"
