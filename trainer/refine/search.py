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
``rounds`` (:attr:`SearchOptions.n_rounds`: moving the object alone, one wide round below 128 driving
simulations, whose finalists differ more than those of rounds that narrow the search; moving the hand too,
2 to 4 rounds from 48, which find what one round's spread in 11 to 17 dimensions misses). The search is the cross-entropy method: each round's candidates are Gaussian about the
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
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from protocol import HandTopology, SimProfile, get_profile
from protocol.profile import HAND_GEOMETRY_RIGID

from ..labels.jobs import capped_sd_m, jobs_of, stable_flags
from ..labels.repairs import settle_rows
from .options import CM, UNSTABLE_COST_CM, Layout, SearchOptions

SCREEN_CHUNK = 2048  # candidates moved and scored at once (the surrogate's forward batch)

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
    ids: np.ndarray | None = None  # (N,) each row's id in the whole set (its generator's seed; default: its index)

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

    def object_pose(self, i: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rotation, translation) of rows ``i``'s objects turned by ``d[:, 3:6]`` about their centres and
        shifted by ``d[:, :3]``."""
        rot, trans, c = self.obj_rot[i], self.obj_trans[i], self.obj_centre[i]
        centre = (rot @ c[..., None])[..., 0] + trans
        new_rot = _rotvec(d[:, 3:6]) @ rot
        return new_rot, centre + d[:, :3] - (new_rot @ c[..., None])[..., 0]

    def hand_turn(self, i: np.ndarray, d: np.ndarray, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
        """(R, shift) of the hand's rigid move about its root: a vertex x goes to R (x - p) + shift (the
        identity without root moves)."""
        p = self.pivot[i]
        if not layout.root:
            return np.tile(np.eye(3), (len(i), 1, 1)), p
        return _rotvec(d[:, 9:12]), p + d[:, 6:9]

    def is_rigid(self, d: np.ndarray, layout: Layout) -> bool:
        """Whether moves ``d`` leave the fingers as they are (the hand moves rigidly, if at all)."""
        curl = layout.curl(d)
        return curl is None or not np.any(curl)

    def move(self, i: np.ndarray, d: np.ndarray, layout: Layout) -> Moved:
        """Rows ``i`` moved by ``d`` (K, layout.dims): the fingers curled through the hand model first, then
        the hand turned and shifted rigidly about its root, and the object about its centre."""
        new_rot, new_trans = self.object_pose(i, d)
        verts, joints, root = self.verts[i], None if self.joints is None else self.joints[i], self.pivot[i]
        fingers_sq = np.zeros(len(i))
        if not self.is_rigid(d, layout):
            if self.articulation is None:
                raise ValueError("finger moves need the hand's articulation (fingers.articulation_of)")
            dv, dj = self.articulation.displacement(i, layout.curl(d))
            verts = verts + dv
            if joints is not None:
                joints = joints + dj
            fingers_sq = (dj ** 2).sum(-1).mean(-1) / CM ** 2
        if layout.root:
            h_turn, shift = self.hand_turn(i, d, layout)
            p, shift = self.pivot[i][:, None], shift[:, None]
            h_turn_t = h_turn.transpose(0, 2, 1)  # row vectors: x @ R^T is R x
            verts = (verts - p) @ h_turn_t + shift
            if joints is not None:
                joints = (joints - p) @ h_turn_t + shift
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


def sd_cm(results, profile: SimProfile) -> np.ndarray:
    """Each result's SD (cm) as the objective counts it: capped at the profile's free fall, a failed
    simulation at the cap."""
    return capped_sd_m(results, profile) / CM


# ------------------------------------------------------------------------------------------ the search


class Simulator:
    """Candidates of rows to the labeller, as jobs, reporting each answer to ``progress``."""

    def __init__(self, labels, rows: Rows, topology: HandTopology, progress=None):
        self.labels, self.rows, self.topology, self.progress = labels, rows, topology, progress
        self.unrepaired = 0  # rows of a quarantined worker that could not be simulated again (marked error)

    def run_moved(self, i: np.ndarray, m: Moved, profile: SimProfile, tag: str, final: bool = False):
        """The results of rows ``i`` moved to ``m``, settled by the audit's repairs (a quarantined worker's
        answers simulated again); ``final``: the scored rows the output reports, after waiting for the
        repairs still running (trainer/labels/repairs.py)."""
        jobs = jobs_of([f"{tag}-row{r}" for r in i], m.verts, self.topology, [self.rows.obj_hash[r] for r in i],
                       m.obj_rot, m.obj_trans, profile)
        futures = self.labels.submit_many(jobs)
        if self.progress:
            for f in futures:
                f.add_done_callback(lambda _: self.progress(1))
        s = settle_rows(self.labels, jobs, [f.result() for f in futures], None if final else 0.0)
        self.unrepaired += len(s.unrepaired)
        return s.results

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
    seconds: float = 0.0  # the surrogate's, DeepSim's descent included
    screen_seconds: float = 0.0  # wall seconds with a screen running (chunks screened at once count once)
    _lock: object = field(default_factory=threading.Lock)
    _active: int = 0
    _since: float = 0.0

    def count(self, scored: int, seconds: float) -> None:
        with self._lock:
            self.scored += scored
            self.seconds += seconds

    @contextmanager
    def screening(self, scored: int):
        """Time one screen of ``scored`` candidates; screens of several chunks at once count once."""
        t0 = time.perf_counter()
        with self._lock:
            if self._active == 0:
                self._since = t0
            self._active += 1
        try:
            yield
        finally:
            t1 = time.perf_counter()
            with self._lock:
                self._active -= 1
                self.scored += scored
                self.seconds += t1 - t0
                if self._active == 0:
                    self.screen_seconds += t1 - self._since

    def score_moves(self, rows: "Rows", i: np.ndarray, d: np.ndarray, layout: Layout,
                    by: str = "sd") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`score` of rows ``i`` moved by ``d``, moved and scored SCREEN_CHUNK candidates at a time (the
        moved hands of a whole round are never held at once), and the fingers' squared move (cm^2)."""
        if not rows.is_rigid(d, layout):
            parts = []
            with self.screening(0):  # the moves count as screening too; score() counts the candidates
                for lo in range(0, len(i), SCREEN_CHUNK):
                    s = slice(lo, lo + SCREEN_CHUNK)
                    mv = rows.move(i[s], d[s], layout)
                    parts.append((*self.score(i[s], mv, by), mv.fingers_sq_cm2))
            return tuple(np.concatenate(x) for x in zip(*parts))
        # rigid moves: the rows' hands as they are, and each candidate's turn and shift (no moved hands made)
        with self.screening(len(i)):
            obj_rot, obj_trans = rows.object_pose(i, d)
            h_rot, shift = rows.hand_turn(i, d, layout)
            off = shift - (h_rot @ rows.pivot[i][..., None])[..., 0]  # R (x - p) + shift = R x + off
            u, base_index = np.unique(i, return_inverse=True)
            sd, logit = self.surrogate.predict_rigid(self.features, rows.verts[u], base_index, h_rot, off, shift,
                                                     obj_rot, obj_trans, self.obj_index[i])
        sd = np.minimum(sd / CM, self.cap_cm)
        return sd, self._guess(sd, logit, by), np.zeros(len(i))

    def _guess(self, sd: np.ndarray, logit: np.ndarray, by: str) -> np.ndarray:
        return UNSTABLE_COST_CM / (1.0 + np.exp(np.clip(logit, -50, 50))) if by == "stable" else sd

    def score(self, i: np.ndarray, m: Moved, by: str = "sd") -> tuple[np.ndarray, np.ndarray]:
        """(the SD head's prediction, the guess the candidates are ranked by), cm, of each moved row: the
        guess is the SD head's, or with ``by="stable"`` UNSTABLE_COST_CM times the class head's probability
        of "unstable"."""
        with self.screening(len(i)):
            sd, logit = self.surrogate.predict(self.features, m.verts, m.root, m.obj_rot, m.obj_trans, self.obj_index[i])
        sd = np.minimum(sd / CM, self.cap_cm)
        return sd, self._guess(sd, logit, by)


def cem(sim: Simulator, rows_idx: np.ndarray, opts: SearchOptions, screen: Screen | None = None,
        sizes: list[int] | None = None, include_input: bool = False, start: np.ndarray | None = None) -> dict:
    """The cross-entropy search of the rows ``rows_idx`` under the driving profile alone, in rounds of
    ``sizes`` simulations per row (default: the options' round sizes). With a ``screen``, each round draws
    ``opts.screen`` candidates (at least the round's size), the surrogate scores them (predicted SD + the
    proximity cost) and only the best are simulated; the simulated costs alone steer the next round.
    ``include_input``: the first candidate of the first round is the input itself. ``start`` (n, dims): the
    first round's mean (default: the input), and, unless ``include_input``, its first candidate, always
    simulated (DeepSim's answer, trainer/refine/descent.py). Returns the best moves
    ``d`` and their stable flags (``drive_stable``), the input's own cost when simulated
    (``drive_input_cost``, cm, else NaN), the ``finalists`` best simulated candidates (``top_d``,
    ``top_stable``), and, with a screen, what it predicted for the candidates simulated (``screen_sd_cm``,
    ``sim_sd_cm``)."""
    drive, lay = get_profile(opts.profile), opts.layout
    sizes = sizes or opts.round_sizes
    n, dims = len(rows_idx), opts.dims
    ids = sim.rows.ids if sim.rows.ids is not None else np.arange(len(sim.rows.verts))
    gens = [np.random.default_rng([opts.seed, int(ids[r]), 1]) for r in rows_idx]  # a row's own, wherever it runs
    mu, sigma = (np.zeros((n, dims)) if start is None else np.array(start, np.float64)), np.tile(opts.sigma0(), (n, 1))
    first = include_input or start is not None  # the first candidate of the first round is given, not drawn
    floor = 0.02 * opts.sigma0()  # the spread never collapses below 2% of the first round's
    best_d, best_cost = np.zeros((n, dims)), np.full(n, np.inf)
    best_stable, input_cost = np.zeros(n, bool), np.full(n, np.nan)
    seen_d, seen_c, seen_s, predicted, simulated = [], [], [], [], []
    for rnd, k in enumerate(sizes):
        m, spread = (max(opts.screen, k), opts.screen_spread) if screen is not None else (k, 1.0)
        cand = mu[:, None] + spread * sigma[:, None] * np.stack([g.standard_normal((m, dims)) for g in gens])
        if rnd == 0 and first:
            cand[:, 0] = 0.0 if include_input else mu  # the input itself, or the start
        if screen is not None:
            flat = np.repeat(rows_idx, m)
            guess_sd, guess, fingers_sq = screen.score_moves(sim.rows, flat, cand.reshape(n * m, dims), lay,
                                                             opts.screen_by)
            guess_sd, guess = guess_sd.reshape(n, m), guess.reshape(n, m)
            guess = guess + proximity_cm(cand.reshape(n * m, dims), opts, fingers_sq).reshape(n, m)
            if rnd == 0 and first:
                guess[:, 0] = -np.inf  # the input (or the start) is always simulated
            pick = np.argsort(guess, 1, kind="stable")[:, :k]
            cand = np.take_along_axis(cand, pick[..., None], 1)
            predicted.append(np.take_along_axis(guess_sd, pick, 1).reshape(-1))
        # the candidates to simulate, moved (the screen's were moved chunk by chunk and let go: moving the
        # picked again gives the same arrays)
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


def job_slots(labels) -> int:
    """Jobs the workers behind ``labels`` (a pool, or a label cache around one) take at once; 0 if unknown."""
    pool = getattr(labels, "pool", labels)
    return int(pool.job_slots()) if hasattr(pool, "job_slots") else 0


def search(labels, rows: Rows, topology: HandTopology, opts: SearchOptions, progress=None,
           screen: Screen | None = None, start: np.ndarray | None = None) -> dict:
    """The search of every row (see the module docstring): per-row arrays of the answer's move ``d``
    (N, layout.dims), its scores under both profiles, and the simulations spent. ``start`` (N, dims): where
    each row's search starts (default: the input; see :func:`cem`)."""
    n, lay = len(rows.verts), opts.layout
    sim = Simulator(labels, rows, topology, progress)
    chunks = [np.arange(a, min(a + opts.chunk, n)) for a in range(0, n, opts.chunk)]
    with ThreadPoolExecutor(opts.chunks_in_flight(job_slots(labels), len(chunks))) as ex:
        parts = list(ex.map(lambda c: cem(sim, c, opts, screen, start=None if start is None else start[c]), chunks))
    cat = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    top_d, top_stable = cat("top_d"), cat("top_stable")
    # the scoring profile: the input and the finalists, in one submission (the pool spreads it); the
    # finalist of the lowest scored cost is the answer, unless the input scores lower still
    score, f = get_profile(opts.score_profile), top_d.shape[1]
    idx = np.arange(n)
    moves = np.concatenate([np.zeros((n, 1, top_d.shape[2])), top_d], 1)  # (n, 1 + f, dims)
    flat = np.repeat(idx, 1 + f)
    mv = rows.move(flat, moves.reshape(n * (1 + f), -1), lay)
    res = sim.run_moved(flat, mv, score, f"score{opts.seed}", final=True)
    cost = (sd_cm(res, score) + proximity_cm(moves.reshape(n * (1 + f), -1), opts, mv.fingers_sq_cm2)).reshape(n, 1 + f)
    pick = 1 + cost[:, 1:].argmin(1)
    keep_input = cost[idx, pick] > cost[:, 0]
    chosen = np.where(keep_input, 0, pick)
    final = [res[i * (1 + f) + c] for i, c in enumerate(chosen)]
    answer = [res[i * (1 + f) + c] for i, c in enumerate(pick)]
    out = {"d": moves[idx, chosen], "before": res[::1 + f], "after": final, "answer_scored": answer,
           "answer_drive_stable": top_stable[idx, pick - 1], "keep_input": keep_input, "cost_before_cm": cost[:, 0],
           "cost_after_cm": cost[idx, chosen], "simulations": np.full(n, sum(opts.round_sizes) + 1 + f),
           "unrepaired": sim.unrepaired}
    if screen is not None:
        out["screen_sd_cm"], out["sim_sd_cm"] = cat("screen_sd_cm"), cat("sim_sd_cm")
    return out
