"""Size limits for everything that crosses a process boundary. One place, so both sides agree."""

from __future__ import annotations

from dataclasses import dataclass

MiB = 1 << 20


@dataclass(frozen=True)
class Limits:
    # A whole encoded message. Zenoh silently drops single puts of ~100 MB (docs/facts.md, Zenoh),
    # so we stay well below that and refuse larger messages loudly instead.
    max_message_bytes: int = 64 * MiB
    # One numpy array inside a message.
    max_array_bytes: int = 32 * MiB
    max_array_ndim: int = 4
    max_string_chars: int = 64 * 1024
    max_container_items: int = 1 << 16
    max_jobs_per_batch: int = 4096
    # Geometry sizes: MANO has 778 vertices; YCB objects a few thousand; room for real scans.
    max_hand_vertices: int = 100_000
    max_object_vertices: int = 1_000_000
    max_object_faces: int = 2_000_000


DEFAULT_LIMITS = Limits()
