"""Where the trainer's tensors live: ``train.device`` resolved to a ``torch.device``, its name for the
logs, the mixed-precision context of the base network, and a block with a set number of CPU threads.

``auto`` picks CUDA when torch sees a CUDA device, else Apple's MPS, else the CPU. Asking for a device
that is not there (``cuda`` on a machine without one) is a configuration error, not a silent fallback.
"""

from __future__ import annotations

import contextlib
import os
import platform

import torch

from .config import ConfigError, check_device


def mps_available() -> bool:
    return bool(getattr(torch.backends, "mps", None)) and torch.backends.mps.is_available()


def resolve_device(spec: str) -> torch.device:
    """The device ``train.device`` names; ConfigError (one line) when it is not available here."""
    check_device(spec)
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("mps") if mps_available() else torch.device("cpu")
    if spec.startswith("cuda"):
        if not torch.cuda.is_available():
            built = f"CUDA {torch.version.cuda}" if torch.version.cuda else "no CUDA"
            raise ConfigError(f"train.device={spec}: torch sees no CUDA device here (torch {torch.__version__}, "
                             f"built with {built}); use train.device=auto or cpu")
        index = int(spec.split(":")[1]) if ":" in spec else torch.cuda.current_device()
        if index >= torch.cuda.device_count():
            raise ConfigError(f"train.device={spec}: there are {torch.cuda.device_count()} CUDA devices")
        return torch.device("cuda", index)
    if spec == "mps" and not mps_available():
        raise ConfigError("train.device=mps: torch sees no MPS device here; use train.device=auto or cpu")
    return torch.device(spec)


def device_name(device: torch.device) -> str:
    """A human name: the GPU's model, or the CPU's with the threads torch uses."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    if device.type == "mps":
        return f"Apple MPS ({platform.machine()})"
    cpu = platform.processor() or platform.machine()
    return f"CPU {cpu} ({torch.get_num_threads()} threads of {os.cpu_count()})"


@contextlib.contextmanager
def torch_threads(n: int):
    """torch computes with ``n`` threads inside the block, and with as many as before after it (e.g. one
    while simulation workers or a renderer need the other cores)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast on CUDA when ``enabled`` (``train.amp``); elsewhere a context that does nothing."""
    if enabled and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
