"""Another mesh of the same hand: a stand-in for MANO and for any remeshed hand with MANO's joints.

:func:`remeshed_hand` subdivides a hand model's mesh (every triangle into four at its edges' midpoints),
smooths it (Taubin's lambda|mu filter, which moves the vertices off the original surface without
shrinking it) and shuffles the vertex order. Every new vertex is a fixed linear mixture ``S`` of the
original vertices, so the skinning weights, shape directions and rest pose carry over through ``S``
(weights clipped at zero and renormalised), and the joint regressor through its pseudo-inverse, so the
joints are the original's exactly. The result is a :class:`~trainer.hand.model.HandModel` like any other:
about four times the vertices, another face list, the same 16 parts and joint tree.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .model import HandModel

TAUBIN = (0.5, -0.53)  # lambda, mu: a low-pass step pair that keeps the volume


def _subdivide(faces: np.ndarray, n_verts: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """(S (V + E, V), new faces): midpoint subdivision as a linear map of the vertices."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    inv = inv.reshape(3, -1).T + n_verts  # (F, 3) midpoint index of edges ab, bc, ca
    rows = np.concatenate([np.arange(n_verts), np.repeat(n_verts + np.arange(len(uniq)), 2)])
    cols = np.concatenate([np.arange(n_verts), uniq.reshape(-1)])
    vals = np.concatenate([np.ones(n_verts), np.full(2 * len(uniq), 0.5)])
    s = sp.csr_matrix((vals, (rows, cols)), shape=(n_verts + len(uniq), n_verts))
    a, b, c = faces.T
    ab, bc, ca = inv.T
    new = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1),
                          np.stack([ab, bc, ca], 1)])
    return s, new


def _umbrella(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """L = (mean of the neighbours) - identity."""
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adj = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adj.data[:] = 1.0  # duplicate edges count once
    deg = np.asarray(adj.sum(1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ adj - sp.identity(n)


def remesh_operator(faces: np.ndarray, n_verts: int, smooth_steps: int = 2, seed: int = 0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(S (V', V) dense, faces (F', 3)): the remeshed vertices are ``S @ verts`` (subdivided, smoothed,
    shuffled by ``seed``)."""
    s, new_faces = _subdivide(np.asarray(faces, np.int64), n_verts)
    lap = _umbrella(new_faces, s.shape[0])
    eye = sp.identity(s.shape[0])
    for _ in range(smooth_steps):
        for w in TAUBIN:
            s = (eye + w * lap) @ s
    perm = np.random.default_rng(seed).permutation(s.shape[0])  # new vertex k is old row perm[k]
    where = np.argsort(perm)
    return np.asarray(s.toarray())[perm], where[new_faces]


def remeshed_hand(hand: HandModel, smooth_steps: int = 2, seed: int = 0) -> HandModel:
    """``hand`` on another mesh (see the module docstring)."""
    s, faces = remesh_operator(hand.faces.numpy(), hand.n_verts, smooth_steps, seed)
    st = torch.tensor(s, dtype=torch.float64)
    d = lambda t: t.detach().double()  # noqa: E731
    w = (st @ d(hand.weights)).clamp(min=0)
    w = w / w.sum(1, keepdim=True)
    shapedirs = torch.einsum("nv,vck->nck", st, d(hand.shapedirs))
    posedirs = None
    if hand.posedirs is not None:  # (P, V*3): mix the vertices of each pose direction
        pd = d(hand.posedirs).reshape(-1, hand.n_verts, 3)
        posedirs = torch.einsum("nv,pvc->pnc", st, pd).reshape(pd.shape[0], -1)
    j_reg = d(hand.j_regressor) @ torch.tensor(np.linalg.pinv(s), dtype=torch.float64)  # J' S = J
    # a fingertip vertex: the new vertex that is most of the old one
    tips = [int(np.argmax(s[:, t])) for t in hand.tip_vertices.tolist()]
    kw = {}
    if hand.pca_components is not None:
        kw = {"pca_components": hand.pca_components.numpy(), "pca_mean": hand.pca_mean.numpy(),
              "num_pca_comps": hand.num_pca_comps, "use_pca": hand.use_pca}
    return HandModel(name=f"{hand.name}-remeshed", v_template=(st @ d(hand.v_template)).numpy(), faces=faces,
                     weights=w.numpy(), shapedirs=shapedirs.numpy(), j_regressor=j_reg.numpy(), tip_vertices=tips,
                     parents=hand.parents, posedirs=None if posedirs is None else posedirs.numpy(),
                     joint_limits=None if hand.joint_limits is None else hand.joint_limits.numpy(),
                     side=hand.side, **kw)
