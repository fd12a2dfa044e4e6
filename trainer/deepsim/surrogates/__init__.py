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


@dataclass(frozen=True)
class HandTemplate:
    """The hand mesh a surrogate was trained on: faces, part labels, a reference pose (metres) and the
    weights that regress the wrist joint from its vertices."""

    faces: np.ndarray
    parts: np.ndarray
    rest_verts: np.ndarray
    wrist_weights: np.ndarray

    @classmethod
    def of_hand(cls, hand) -> "HandTemplate":
        """From a hand model of trainer.hand."""
        with torch.no_grad():
            rest = hand.rest().verts[0].double().numpy()
        return cls(hand.faces.numpy(), hand.parts.numpy(), rest, hand.j_regressor[0].double().numpy())

    def to_checkpoint(self) -> dict:
        return {k: torch.as_tensor(getattr(self, k)) for k in ("faces", "parts", "rest_verts", "wrist_weights")}

    @classmethod
    def of_surrogate(cls, s: "Surrogate") -> "HandTemplate":
        if s.hand_template is not None:
            return cls(*(np.asarray(s.hand_template[k].numpy()) for k in ("faces", "parts", "rest_verts",
                                                                          "wrist_weights")))
        if s.card.get("hand_model") != "procedural":
            raise SurrogateError(f"surrogate {s.name}: its checkpoint has no hand_template and its hand "
                                 f"({s.card.get('hand_model')}) is not the embedded one")
        from ...hand import load_hand

        t = cls.of_hand(load_hand("procedural"))
        if topology_key(t.faces, t.parts) != s.card.get("hand_topology"):
            raise SurrogateError(f"surrogate {s.name}: trained for a procedural hand of topology "
                                 f"{str(s.card.get('hand_topology'))[:12]}, not today's")
        return t


@dataclass(eq=False)
class Surrogate:
    """A fitted near-field surrogate and its card (what it was trained on and how well it does)."""

    model: torch.nn.Module
    variant: str
    card: dict
    name: str
    hand_template: dict | None = None  # the checkpoint's, when it has one
    _features: dict = field(default_factory=dict)
    _points: dict = field(default_factory=dict)
    _template: "HandTemplate | None" = None

    @property
    def profile(self) -> str:
        return self.card["profile"]

    @property
    def threshold_m(self) -> float:
        """The stable side's threshold of the profile its labels came from."""
        from protocol import get_profile

        return get_profile(self.profile).stable_threshold_m

    def check(self, topology_faces: np.ndarray, topology_parts: np.ndarray, profile: str) -> None:
        """SurrogateError unless this surrogate can read this hand (its parts are the template's: see
        :meth:`check_topology`) and was trained on this profile's labels."""
        self.check_topology(topology_faces, topology_parts)
        if profile != self.profile:
            raise SurrogateError(f"surrogate {self.name}: trained on {self.profile} labels, but the search is driven "
                                 f"by {profile}; drive it with --profile {self.profile}")

    def check_topology(self, topology_faces: np.ndarray, topology_parts: np.ndarray) -> None:
        """SurrogateError unless this hand has the part labels of the surrogate's template (MANO's 16
        joints): any mesh of such a hand is read through its template points (trainer/deepsim/hand_points.py),
        whatever its vertex count and order."""
        from ..hand_points import HandPointsError, check_parts

        try:
            check_parts(np.asarray(topology_parts), self.template.parts,
                        f"this hand ({len(topology_parts)} vertices)")
        except HandPointsError as exc:
            raise SurrogateError(f"surrogate {self.name}: trained for the {self.card.get('hand_model', '?')} hand's "
                                 f"parts; {exc}") from None

    def is_template(self, topology) -> bool:
        """Whether ``topology`` (a protocol.HandTopology) is the template's own mesh (read as it is)."""
        return topology_key(topology.faces, topology.parts) == self.card.get("hand_topology")

    @property
    def template(self) -> "HandTemplate":
        """The mesh the surrogate was trained on (its checkpoint's ``hand_template``, or the procedural
        hand's for a checkpoint of the procedural hand without one)."""
        if self._template is None:
            self._template = HandTemplate.of_surrogate(self)
        return self._template

    def hand_points(self, topology):
        """The map from ``topology``'s vertices to the template's points (trainer/deepsim/hand_points.py),
        fitted once per topology; None for the template's own mesh. The topology needs a reference pose
        (``rest_verts``) unless it is the template's."""
        from ..hand_points import HandPointsError, fit_hand_points

        self.check_topology(topology.faces, topology.parts)
        if self.is_template(topology):
            return None
        key = topology.hash
        if key not in self._points:
            if topology.rest_verts is None:
                raise SurrogateError(f"surrogate {self.name}: a {topology.n_verts}-vertex hand other than its template "
                                     "needs a reference pose (hand_rest_verts) to find the template's points on")
            t = self.template
            try:
                self._points[key] = fit_hand_points(t.rest_verts, t.parts, topology.rest_verts, topology.faces,
                                                    topology.parts)
            except HandPointsError as exc:
                raise SurrogateError(f"surrogate {self.name}: {exc}") from None
        return self._points[key]

    def wrist(self, verts: np.ndarray, hand_points=None) -> np.ndarray:
        """(K, 3) the wrist joint (the root the surrogate reads) regressed from hand meshes (K, V, 3): the
        template's joint regressor on the template's points."""
        pts = np.asarray(verts, np.float64) if hand_points is None else hand_points.numpy(verts)
        return np.einsum("v,kvc->kc", self.template.wrist_weights, pts)

    def features(self, table, topology):
        """The near-field features for ``table``'s objects (an ObjectTable) and hands of ``topology`` (a
        protocol.HandTopology: the template's, or another read through :meth:`hand_points`), at the SDF
        resolution the surrogate was trained with; built once per table and topology."""
        from ..models import ObjectGeometry
        from ..nearfield import NearFieldFeatures

        key = (id(table), topology.hash)
        if key not in self._features:
            res = int(self.card.get("sdf_resolution", 48))
            geometry = table.geometry
            if getattr(table, "sdf_resolution", res) != res:
                from ...geometry import SDFGrid

                geometry = [ObjectGeometry(m.name, torch.tensor(m.surface_points, dtype=torch.float32),
                                           SDFGrid.from_mesh(m.verts, m.faces, res)) for m in table.models]
            t = self.template
            self._features[key] = NearFieldFeatures(geometry, torch.as_tensor(t.faces, dtype=torch.long),
                                                    len(t.parts), hand_points=self.hand_points(topology))
        return self._features[key]

    def predict(self, features, verts: np.ndarray, root: np.ndarray, obj_rot: np.ndarray, obj_trans: np.ndarray,
                obj_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(predicted SD in metres, logit of stable), each (K,), of K configurations: hand ``verts``
        (K, V, 3), ``root`` (K, 3), the object pose (K, 3, 3) and (K, 3), ``obj_index`` (K,) into the
        features' objects."""
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        return self._forward_batches(len(verts), lambda s: features(
            f32(verts[s]), f32(root[s]), f32(obj_rot[s]), f32(obj_trans[s]), torch.as_tensor(obj_index[s]).long()))

    def _forward_batches(self, n: int, features_of) -> tuple[np.ndarray, np.ndarray]:
        """(SD in metres, logit of stable) of n configurations, BATCH at a time: ``features_of(slice)`` gives
        a batch's features."""
        sd, logit = [], []
        with torch.no_grad():
            for lo in range(0, n, BATCH):
                y = self.model.outputs(features_of(slice(lo, lo + BATCH)))
                sd.append(self.model._sd(y[:, 0]))
                logit.append(y[:, 1])
        return torch.cat(sd).double().numpy(), torch.cat(logit).double().numpy()

    def predict_rigid(self, features, base_verts: np.ndarray, base_index: np.ndarray, hand_rot: np.ndarray,
                       hand_off: np.ndarray, root: np.ndarray, obj_rot: np.ndarray, obj_trans: np.ndarray,
                       obj_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`Surrogate.predict` of configurations whose hands are rigid moves of a few hands: configuration
        k's hand is ``hand_rot[k] @ base_verts[base_index[k]] + hand_off[k]`` (NearFieldFeatures.rigid)."""
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        base = f32(base_verts)
        return self._forward_batches(len(base_index), lambda s: features.rigid(
            base, torch.as_tensor(np.asarray(base_index[s])), f32(hand_rot[s]), f32(hand_off[s]), f32(root[s]),
            f32(obj_rot[s]), f32(obj_trans[s]), torch.as_tensor(obj_index[s]).long()))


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
    return Surrogate(model, d["variant"], card, str(name_or_path), d.get("hand_template"))


__all__ = ["DEFAULT_NAME", "HandTemplate", "Surrogate", "SurrogateError", "load_surrogate", "surrogate_path", "topology_key"]
