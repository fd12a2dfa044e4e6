"""Reading checkpoints without running code from them, and writing them whole.

A checkpoint of ``trainer train`` (and the refinement's warm-up cache) holds only dicts, lists, tuples,
tensors, numbers, strings, bytes (packed msgpack results) and None: ``torch.load(..., weights_only=True)``
reads it, and a file that would need pickle to import and call something is refused. An older or
foreign file that needs the unsafe path loads only when asked for explicitly, with
``DEEPSIMHO_UNSAFE_CHECKPOINTS=1`` (docs/environment.md), and only from a source you trust.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
from pathlib import Path

import torch

from simworker.results import atomic_write

from .config import ConfigError

log = logging.getLogger("trainer.training.checkpoint_io")

UNSAFE_ENV = "DEEPSIMHO_UNSAFE_CHECKPOINTS"


class UnsafeCheckpointError(ConfigError):
    """A checkpoint that ``weights_only=True`` refuses; the message is one line (a ValueError, so the
    commands report it and exit 2)."""


def unsafe_allowed() -> bool:
    return os.environ.get(UNSAFE_ENV, "") == "1"


def load_checkpoint_file(path: str | Path, map_location=None):
    """``torch.load(path, weights_only=True)``; where that refuses the file, an
    :class:`UnsafeCheckpointError` naming it, or (with ``DEEPSIMHO_UNSAFE_CHECKPOINTS=1``) the full
    unpickler after a warning."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(exc))
        what = f"it refers to {found.group(1)}" if found else "it holds objects other than tensors and plain data"
        if not unsafe_allowed():
            raise UnsafeCheckpointError(
                f"{path}: refused to load with weights_only=True ({what}; loading it could run code from the "
                f"file); if you trust its source, set {UNSAFE_ENV}=1 to allow it") from None
        log.warning("%s: loading with weights_only=False (%s) because %s=1", path, what, UNSAFE_ENV)
        return torch.load(path, map_location=map_location, weights_only=False)


def save_checkpoint_file(obj, path: str | Path) -> Path:
    """``torch.save(obj)`` to ``path`` through :func:`simworker.results.atomic_write`: a run killed while it
    writes leaves the last complete file (or none), never half of one that a resume would load."""
    with atomic_write(path) as f:
        torch.save(obj, f)
    return Path(path)
