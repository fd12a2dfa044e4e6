"""The contract between the trainer and the simulation workers.

Depends on numpy and msgpack only; both sides import it and it imports neither.
"""

from .codec import ALLOWED_DTYPES, packb, unpackb
from .errors import CodecError, ProtocolError
from .limits import DEFAULT_LIMITS, Limits
from .messages import (
    PROTOCOL_VERSION,
    STATUS_DIVERGED,
    STATUS_ERROR,
    STATUS_INVALID,
    STATUS_OK,
    STATUSES,
    Decomposition,
    HandTopology,
    JobProblem,
    ObjectMesh,
    SimJob,
    SimResult,
    asset_from_wire,
    error_from_wire,
    error_to_wire,
    jobs_from_wire,
    job_batch_to_wire,
    result_batch_to_wire,
    results_from_wire,
)
from .keys import DEFAULT_NAMESPACE, Keys
from .profile import (
    DEEPSIMHO_V1,
    DEEPSIMHO_V1_FAST,
    DEEPSIMHO_V1_WARP,
    DEFAULT_PROFILE_NAME,
    DecompositionParams,
    SimProfile,
    get_profile,
    profile_names,
)

__all__ = [
    "Decomposition",
    "DEFAULT_NAMESPACE", "JobProblem", "Keys", "asset_from_wire", "error_from_wire", "error_to_wire",
    "job_batch_to_wire", "jobs_from_wire", "result_batch_to_wire", "results_from_wire",
    "ALLOWED_DTYPES", "CodecError", "DEEPSIMHO_V1", "DEEPSIMHO_V1_FAST", "DEEPSIMHO_V1_WARP",
    "DEFAULT_LIMITS",
    "DEFAULT_PROFILE_NAME", "DecompositionParams", "HandTopology", "Limits", "ObjectMesh",
    "PROTOCOL_VERSION", "ProtocolError", "STATUSES", "STATUS_DIVERGED", "STATUS_ERROR",
    "STATUS_INVALID", "STATUS_OK", "SimJob", "SimProfile", "SimResult", "get_profile", "packb",
    "profile_names", "unpackb",
]
