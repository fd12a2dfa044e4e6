"""DeepSim: the network that imitates the simulator, and what a user needs of it.

- :mod:`.stability`: the stability loss on plain tensors for any training loop (:class:`StabilityLoss`,
  :class:`Stability`, :func:`object_from_mesh`, the paper's :func:`stability_mask`).
"""

from .stability import Stability, StabilityLoss, frozen, object_from_mesh, stability_mask

__all__ = ["Stability", "StabilityLoss", "frozen", "object_from_mesh", "stability_mask"]
