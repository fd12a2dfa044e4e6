"""Simulation profiles: every number that decides a stability label, in one frozen, hashable place.

A profile is data. The worker builds its MuJoCo scene from it (``simworker.scene``), every result
names the profile and its hash, and the trainer's label cache keys on the hash, so a label can always
be traced back to the exact physics that produced it.

Frames and units: gravity is in the simulation frame, which is the OpenCV camera frame (x right,
y down, z forward), in m/s^2. Lengths are metres, times seconds, densities kg/m^3.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, field

# The hand geometry modes a profile can ask for.
HAND_GEOMETRY_EXACT = "exact"  # hull of each part's posed vertices, compiled per configuration
HAND_GEOMETRY_RIGID = "rigid"  # parts compiled once from a reference pose, then moved rigidly
HAND_GEOMETRY_MODES = (HAND_GEOMETRY_EXACT, HAND_GEOMETRY_RIGID)

# The physics engines a profile can name. MuJoCo Warp (float32, its own collision code, many worlds
# at once on a GPU) is not bit-identical to CPU MuJoCo, so its labels carry a profile of their own.
ENGINE_MUJOCO = "mujoco"
ENGINE_MUJOCO_WARP = "mujoco-warp"
ENGINES = (ENGINE_MUJOCO, ENGINE_MUJOCO_WARP)


@dataclass(frozen=True)
class DecompositionParams:
    """CoACD parameters for splitting an object into convex pieces (they change the collision shape)."""

    threshold: float = 0.05
    max_convex_hull: int = -1
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 50
    resolution: int = 2000
    mcts_nodes: int = 20
    mcts_iterations: int = 150
    mcts_max_depth: int = 3
    merge: bool = True
    max_ch_vertex: int = 256
    seed: int = 0


@dataclass(frozen=True)
class SimProfile:
    """One named, versioned simulation recipe.

    The defaults reproduce DeepSimHO: a static hand welded to the world, the object on a free joint,
    an adhesion actuator on the hand (gain 100, ctrl 10, so at most 1000 N), gravity 9.8 m/s^2 along
    +y of the camera frame, 100 steps of MuJoCo's default 0.002 s (0.2 s, the paper's "SD after
    200 ms"), and MuJoCo's default contact parameters written out explicitly so that a change of
    MuJoCo defaults cannot silently change our labels.
    """

    name: str
    version: int
    timestep_s: float = 0.002
    n_steps: int = 100
    gravity_mps2: tuple[float, float, float] = (0.0, 9.8, 0.0)
    adhesion_gain: float = 100.0
    adhesion_ctrl: float = 10.0
    adhesion_ctrlrange: tuple[float, float] = (0.0, 10.0)
    integrator: str = "Euler"
    solver: str = "Newton"
    cone: str = "pyramidal"
    solver_iterations: int = 100
    solver_tolerance: float = 1e-8
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    solref: tuple[float, float] = (0.02, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)
    contact_margin_m: float = 0.0
    object_density_kgpm3: float = 1000.0
    trajectory_every_steps: int = 10
    stable_threshold_m: float = 0.01
    hand_geometry: str = HAND_GEOMETRY_EXACT
    decomposition: DecompositionParams = field(default_factory=DecompositionParams)
    # Left out of to_dict (so of the JSON and the hash) at its default, so that the profiles made
    # before the field existed keep their hashes.
    engine: str = ENGINE_MUJOCO

    def __post_init__(self) -> None:
        if self.hand_geometry not in HAND_GEOMETRY_MODES:
            raise ValueError(f"hand_geometry must be one of {HAND_GEOMETRY_MODES}, got {self.hand_geometry!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.engine == ENGINE_MUJOCO_WARP and self.hand_geometry != HAND_GEOMETRY_RIGID:
            raise ValueError("the mujoco-warp engine needs hand_geometry='rigid' (parallel worlds share one model)")
        if self.n_steps <= 0 or self.trajectory_every_steps <= 0:
            raise ValueError("n_steps and trajectory_every_steps must be positive")
        if self.n_steps % self.trajectory_every_steps:
            raise ValueError("n_steps must be a multiple of trajectory_every_steps")

    @property
    def n_trajectory_samples(self) -> int:
        """Samples in a trajectory: the object origin after every ``trajectory_every_steps`` steps."""
        return self.n_steps // self.trajectory_every_steps

    @property
    def duration_s(self) -> float:
        return self.n_steps * self.timestep_s

    @property
    def sd_cap_m(self) -> float:
        """The displacement of a free fall over the run (semi-implicit Euler from rest:
        |g| dt^2 n (n + 1) / 2, 0.198 m for deepsimho-v1): what an object the hand does not hold moves.
        The metrics count a prediction whose simulation failed (diverged, invalid) as unstable with
        this SD. Derived from the fields, not one of them: the hash does not change."""
        g = float(sum(x * x for x in self.gravity_mps2) ** 0.5)
        return g * self.timestep_s ** 2 * self.n_steps * (self.n_steps + 1) / 2

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if d["engine"] == ENGINE_MUJOCO:
            del d["engine"]
        return d

    def to_json(self) -> str:
        """Canonical JSON: sorted keys, no whitespace; the input of :attr:`hash`."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @functools.cached_property
    def hash(self) -> str:
        """Content hash of every field (name and version included), 16 hex digits. Computed once per
        instance (the fields are frozen; every job checks it, and hashing costs about 1 ms)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, d: dict) -> "SimProfile":
        d = dict(d)
        d["decomposition"] = DecompositionParams(**d.get("decomposition", {}))
        for k in ("gravity_mps2", "adhesion_ctrlrange", "friction", "solref", "solimp"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


DEFAULT_PROFILE_NAME = "deepsimho-v1"

_PROFILES: dict[str, SimProfile] = {}


def register_profile(profile: SimProfile) -> SimProfile:
    if profile.name in _PROFILES and _PROFILES[profile.name] != profile:
        raise ValueError(f"profile {profile.name!r} is already registered with other values")
    _PROFILES[profile.name] = profile
    return profile


DEEPSIMHO_V1 = register_profile(SimProfile(name=DEFAULT_PROFILE_NAME, version=1))
# Same physics, hand parts compiled once per (hand topology, object) and moved rigidly per
# configuration: much faster, exact when the parts move rigidly (see benchmarks/sim_throughput.py).
DEEPSIMHO_V1_FAST = register_profile(
    SimProfile(name="deepsimho-v1-fast", version=1, hand_geometry=HAND_GEOMETRY_RIGID)
)
# deepsimho-v1-fast's recipe run by MuJoCo Warp: a batch of configurations of one (hand topology,
# object) in parallel worlds of one model (simworker/warp_backend.py, `simworker serve --backend warp`).
# Float32 and MJWarp's own collision code: close to deepsimho-v1, not bit-identical
# (benchmarks/warp_check.py measures by how much).
DEEPSIMHO_V1_WARP = register_profile(
    SimProfile(name="deepsimho-v1-warp", version=1, hand_geometry=HAND_GEOMETRY_RIGID, engine=ENGINE_MUJOCO_WARP)
)


def get_profile(name: str) -> SimProfile:
    try:
        return _PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown simulation profile {name!r}; known: {', '.join(sorted(_PROFILES))}") from None


def profile_names() -> list[str]:
    return sorted(_PROFILES)
