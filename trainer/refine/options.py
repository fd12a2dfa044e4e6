"""What a refinement search may move and how it spends its simulations: :class:`SearchOptions` and the
layout of a move's vector (:class:`Layout`). The objective and the search are described in
:mod:`trainer.refine.search`; docs/refine.md says which choices mattered."""

from __future__ import annotations

import dataclasses

from dataclasses import dataclass

import numpy as np

from protocol import get_profile

CM = 0.01  # metres in a centimetre: the objective's unit
MOVES = ("object", "object+root", "object+fingers", "object+root+fingers")  # what a search may move
N_FINGER_DIMS = 5  # one curl per finger (trainer/refine/fingers.py)
SMALL_BUDGET = 16  # below it, 2 finalists instead of 4
SCREEN_BY = ("sd", "stable")
UNSTABLE_COST_CM = 2.0  # screen_by="stable": what a candidate predicted unstable is expected to cost (the noisy inputs' median SD)
ROW_BLOCK = 128  # rows are batched in blocks of this many (DeepSim's descent, the articulation's fit; the
# search's chunks divide it): a shard of whole blocks (trainer refine --shard) gets the bits of the whole run
MIN_CHUNKS_IN_FLIGHT = 2  # one screened while another is simulated
MAX_CHUNKS_IN_FLIGHT = 16  # threads of the client: beyond it the screening itself is the limit
ONE_ROUND_BELOW = 128  # object moves: driving simulations under which the search is one round (docs/refine.md)
HAND_ROUNDS_FROM = 48  # moves of the hand: rounds from this many driving simulations (lost at 27, won at 59)
HAND_ROUND_SIMS = 30  # moves of the hand: about this many driving simulations a round, 2 to 4 rounds
STARTS = ("input", "deepsim")  # where the search starts: the input, or DeepSim's answer (trainer/refine/descent.py)
# with a surrogate and no start given, the search starts from DeepSim's answer: better at every budget and
# move set measured, 8 to 128 simulations (docs/refine.md, "DeepSim alone, and DeepSim first")
START_WITH_SURROGATE = "deepsim"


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

    budget: int = 128  # simulations per sample in all: the input's score, the search's, the finalists'; 0: DeepSim alone
    moves: str = "object"  # one of MOVES
    rounds: int | None = None  # None: the rule of n_rounds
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
    start: str | None = None  # one of STARTS; None: "deepsim" at a budget of 0 or with a surrogate, else "input"
    descent_steps: int = 40  # DeepSim's descent (start="deepsim"): Adam steps per sample
    descent_lr: float = 0.15  # its step, in units of the first round's spread
    chunk: int = 32  # rows searched together: each round's candidates of a chunk go out in one submission
    parallel_chunks: int | None = None  # chunks in flight (None: chunks_in_flight, enough for every worker's slots)

    def __post_init__(self):
        Layout.of(self.moves)
        if self.screen_by not in SCREEN_BY:
            raise ValueError(f"search: screen_by must be one of {', '.join(SCREEN_BY)}, got {self.screen_by!r}")
        if self.start is not None and self.start not in STARTS:
            raise ValueError(f"search: start must be one of {', '.join(STARTS)}, got {self.start!r}")
        if self.budget < 0:
            raise ValueError(f"search: budget must be at least 0 (0: DeepSim alone), got {self.budget}")
        if self.budget == 0 and self.start == "input":
            raise ValueError("search: a budget of 0 simulations is DeepSim's descent alone: it starts from DeepSim")
        for name in ("chunk", "screen", "descent_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"search: {name} must be at least 1, got {getattr(self, name)}")
        for name in ("rounds", "finalists", "elite", "parallel_chunks"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"search: {name} must be at least 1, got {getattr(self, name)}")
        if not (np.isfinite(self.descent_lr) and self.descent_lr > 0):
            raise ValueError(f"search: descent_lr must be a finite number > 0, got {self.descent_lr}")
        if self.budget == 0:
            pass  # no search: nothing below applies
        elif self.drive < self.n_rounds:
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
    def starts_from(self) -> str:
        """Where the search starts (``start`` resolved without knowing of a surrogate): DeepSim's answer at a
        budget of 0, else the input. :meth:`with_surrogate` resolves it for a screened search."""
        return self.start or ("deepsim" if self.budget == 0 else "input")

    def with_surrogate(self) -> "SearchOptions":
        """These options for a search with a surrogate: no start given, it starts from DeepSim's answer
        (START_WITH_SURROGATE)."""
        return self if self.start is not None else dataclasses.replace(self, start=START_WITH_SURROGATE)

    @property
    def n_finalists(self) -> int:
        if self.budget == 0:
            return 0
        return self.finalists if self.finalists is not None else (4 if self.budget >= SMALL_BUDGET else 2)

    @property
    def drive(self) -> int:
        """Simulations per sample under the driving profile."""
        return max(0, self.budget - 1 - self.n_finalists)

    def chunks_in_flight(self, job_slots: int, n_chunks: int) -> int:
        """Chunks searched at once (``parallel_chunks``, else by the workers' job slots): at least two, so that
        one chunk is screened while another's candidates are simulated, and as many as it takes for one round
        of each to fill ``job_slots`` (every worker's batch size times its batches in flight) twice over,
        so that no worker waits at the end of a round; at most MAX_CHUNKS_IN_FLIGHT and ``n_chunks``."""
        if self.parallel_chunks is not None:
            return self.parallel_chunks
        per_chunk = self.chunk * max(1, min(self.round_sizes or [1]))  # the jobs of one round of one chunk
        want = max(MIN_CHUNKS_IN_FLIGHT, -(-2 * job_slots // per_chunk))
        return max(1, min(want, MAX_CHUNKS_IN_FLIGHT, n_chunks))

    @property
    def n_rounds(self) -> int:
        """Rounds of the search: ``rounds``, else by the rule measured in docs/refine.md (the rounds study).
        Moving the object alone, one wide round below ONE_ROUND_BELOW driving simulations (rounds that
        narrow it lost at 16 to 64), else up to 4 of at least 16. Moving the hand's root or fingers too
        (11 to 17 values), one round below HAND_ROUNDS_FROM, else 2 to 4 rounds of about HAND_ROUND_SIMS:
        there the later rounds find what one round's random spread in many dimensions misses."""
        if self.budget == 0:
            return 0
        if self.rounds is not None:
            return self.rounds
        lay = self.layout
        if lay.root or lay.fingers:
            return 1 if self.drive < HAND_ROUNDS_FROM else max(2, min(4, self.drive // HAND_ROUND_SIMS))
        return 1 if self.drive < ONE_ROUND_BELOW else min(4, self.drive // 16)

    @property
    def round_sizes(self) -> list[int]:
        if self.budget == 0:
            return []
        r = max(1, self.n_rounds)
        return [self.drive // r + (1 if k < self.drive % r else 0) for k in range(r)]

    @property
    def n_elite(self) -> int:
        if self.elite is not None or not self.round_sizes:
            return self.elite or 0
        return max(2, round(3 * min(self.round_sizes) / 16))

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
