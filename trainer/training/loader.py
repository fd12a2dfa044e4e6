"""Training batches by step, decoded ahead by worker processes and copied to the training device.

A batch is a pure function of (seed, step) (:class:`trainer.training.batches.Batcher`), so worker processes can
decode the coming steps' images while the trainer works and still give exactly the batches the
training process would have made: :class:`StepBatches` is a torch ``Dataset`` indexed by step, read
by a ``DataLoader`` (``data.num_workers`` processes, 2 batches ahead each, pinned memory on CUDA)
whose sampler is the run of steps from the one asked for. Asking for another step than the next one
(a resume, a rebuilt batch) starts a new run of the loader there.
"""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader, Dataset

from .batches import Batch, Batcher


class StepBatches(Dataset):
    """``dataset[step]`` is ``(step, batcher.batch(step))``."""

    def __init__(self, batcher: Batcher):
        self.batcher = batcher

    def __getitem__(self, step: int) -> tuple[int, Batch]:
        return step, self.batcher.batch(int(step))


class BatchStream:
    """``stream(step)``: the batch of ``step`` on ``device``. With ``num_workers`` > 0 the following
    steps (up to ``end``) are decoded ahead in worker processes."""

    def __init__(self, batcher: Batcher, device: torch.device, num_workers: int = 0, end: int | None = None,
                 prefetch_factor: int = 2):
        self.batcher, self.device, self.num_workers = batcher, device, num_workers
        self.end, self.prefetch_factor = end, prefetch_factor
        self.pin = device.type == "cuda"
        self._it, self._next = None, None

    def __call__(self, step: int) -> Batch:
        if self.num_workers == 0 or (self.end is not None and step >= self.end):
            b = self.batcher.batch(step)
            if self.pin:
                b = b.pin_memory()
        else:
            if step != self._next:
                self._start(step)
            got, b = next(self._it)
            assert got == step, (got, step)
            self._next = step + 1
        return b.to(self.device, non_blocking=self.pin)

    def _start(self, step: int) -> None:
        self.close()
        steps = range(step, self.end if self.end is not None else 2**62)
        loader = DataLoader(StepBatches(self.batcher), batch_size=None, sampler=steps, num_workers=self.num_workers,
                            pin_memory=self.pin, prefetch_factor=self.prefetch_factor, persistent_workers=False)
        self._it = iter(loader)

    def close(self) -> None:
        """Stop the worker processes (a new run of steps starts them again)."""
        if self._it is not None:
            shutdown = getattr(self._it, "_shutdown_workers", None)
            if shutdown is not None:
                shutdown()
            self._it, self._next = None, None
