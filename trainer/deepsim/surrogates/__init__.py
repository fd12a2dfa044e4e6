"""Surrogates that ship with the package, and loading any surrogate checkpoint with its card.

``load_surrogate("default")`` is the near-field PointNet fitted on a label bank of the procedural hand
(its card, ``default.md`` beside it and ``card`` in the checkpoint, says on what, how well, and how to
make it again); ``load_surrogate(PATH)`` reads a checkpoint written by
:func:`trainer.deepsim.fit.save_surrogate`. A :class:`Surrogate` answers for one hand topology and the
profile its labels came from: :meth:`Surrogate.check` refuses anything else with one line.

:meth:`Surrogate.predict` scores many configurations in batched forwards, without gradient: the
predicted SD (metres) and the logit of "stable", camera frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
DEFAULT_NAME = "default"
BATCH = 2048  # configurations per forward


class SurrogateError(ValueError):
    """A surrogate that cannot be used here, in one line."""


def topology_key(faces: np.ndarray, parts: np.ndarray) -> str:
    """What a surrogate's hand must be: the content hash of its faces and part labels (not its pose)."""
    from protocol import HandTopology

    return HandTopology(faces, parts).hash


def surrogate_path(name_or_path: str | Path) -> Path:
    """The checkpoint file of a shipped surrogate's name, or the path itself."""
    if str(name_or_path) == DEFAULT_NAME:
        return HERE / f"{DEFAULT_NAME}.pt"
    return Path(name_or_path)


@dataclass(eq=False)
class Surrogate:
    """A fitted near-field surrogate and its card (what it was trained on and how well it does)."""

    model: torch.nn.Module
    variant: str
    card: dict
    name: str
    _features: dict = field(default_factory=dict)

    @property
    def profile(self) -> str:
        return self.card["profile"]

    @property
    def threshold_m(self) -> float:
        """The stable side's threshold of the profile its labels came from."""
        from protocol import get_profile

        return get_profile(self.profile).stable_threshold_m

    def check(self, topology_faces: np.ndarray, topology_parts: np.ndarray, profile: str) -> None:
        """SurrogateError unless this surrogate was trained for this hand topology and on this profile's
        labels."""
        self.check_topology(topology_faces, topology_parts)
        if profile != self.profile:
            raise SurrogateError(f"surrogate {self.name}: trained on {self.profile} labels, but the search is driven "
                                 f"by {profile}; drive it with --profile {self.profile}")

    def check_topology(self, topology_faces: np.ndarray, topology_parts: np.ndarray) -> None:
        """SurrogateError unless this surrogate was trained for this hand topology."""
        want = self.card.get("hand_topology")
        got = topology_key(topology_faces, topology_parts)
        if want != got:
            raise SurrogateError(f"surrogate {self.name}: trained for the {self.card.get('hand_model', '?')} hand "
                                 f"({self.card.get('hand_verts', '?')} vertices, topology {str(want)[:12]}), not this "
                                 f"one ({len(topology_parts)} vertices, topology {got[:12]})")

    def features(self, table, hand_faces: np.ndarray, n_verts: int):
        """The near-field features for ``table``'s objects (an ObjectTable), at the SDF resolution the
        surrogate was trained with; built once per table."""
        from ..models import ObjectGeometry
        from ..nearfield import NearFieldFeatures

        key = id(table)
        if key not in self._features:
            res = int(self.card.get("sdf_resolution", 48))
            geometry = table.geometry
            if getattr(table, "sdf_resolution", res) != res:
                from ...geometry import SDFGrid

                geometry = [ObjectGeometry(m.name, torch.tensor(m.surface_points, dtype=torch.float32),
                                           SDFGrid.from_mesh(m.verts, m.faces, res)) for m in table.models]
            self._features[key] = NearFieldFeatures(geometry, torch.as_tensor(hand_faces, dtype=torch.long), n_verts)
        return self._features[key]

    def predict(self, features, verts: np.ndarray, root: np.ndarray, obj_rot: np.ndarray, obj_trans: np.ndarray,
                obj_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(predicted SD in metres, logit of stable), each (K,), of K configurations: hand ``verts``
        (K, V, 3), ``root`` (K, 3), the object pose (K, 3, 3) and (K, 3), ``obj_index`` (K,) into the
        features' objects."""
        sd, logit = [], []
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        with torch.no_grad():
            for lo in range(0, len(verts), BATCH):
                s = slice(lo, lo + BATCH)
                x = features(f32(verts[s]), f32(root[s]), f32(obj_rot[s]), f32(obj_trans[s]),
                             torch.as_tensor(obj_index[s]).long())
                y = self.model.outputs(x)
                sd.append(self.model._sd(y[:, 0]))
                logit.append(y[:, 1])
        return torch.cat(sd).double().numpy(), torch.cat(logit).double().numpy()


def load_surrogate(name_or_path: str | Path) -> Surrogate:
    """A surrogate by name (``default``) or checkpoint file; SurrogateError names what is wrong."""
    from ..nearfield import make_surrogate

    path = surrogate_path(name_or_path)
    if not path.is_file():
        raise SurrogateError(f"surrogate {name_or_path}: no such file {path}")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise SurrogateError(f"surrogate {name_or_path}: not a surrogate checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(d, dict) or d.get("kind") != "deepsim-surrogate" or "card" not in d.get("meta", {}):
        raise SurrogateError(f"surrogate {name_or_path}: not a surrogate checkpoint with a card "
                             "(trainer.deepsim.fit.save_surrogate writes them)")
    card = d["meta"]["card"]
    try:
        model = make_surrogate(d["variant"], **card.get("model_options", {}))
        model.load_state_dict(d["deepsim"])
    except (ValueError, RuntimeError, TypeError) as exc:
        raise SurrogateError(f"surrogate {name_or_path}: its weights do not fit a {d['variant']} surrogate "
                             f"({str(exc).splitlines()[0]})") from None
    model.eval().requires_grad_(False)
    return Surrogate(model, d["variant"], card, str(name_or_path))


__all__ = ["DEFAULT_NAME", "Surrogate", "SurrogateError", "load_surrogate", "surrogate_path", "topology_key"]
