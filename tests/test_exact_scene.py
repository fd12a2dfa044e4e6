"""The exact mode's kept scene (simworker/exact.py) compiles the very model the scene's MJCF text does,
job after job, and a job MuJoCo cannot compile leaves it usable for the next."""

import numpy as np
import pytest

from protocol import DEEPSIMHO_V1
from simworker.batch import make_simulator
from simworker.exact import ExactHandScene
from simworker.scene import build_scene


@pytest.fixture(scope="module")
def setup():
    from examples.make_example import make_configs

    batch, _ = make_configs(12, 3, 0.03)
    sim = make_simulator(batch, None)
    obj = sim.prepared_object(DEEPSIMHO_V1, batch.object.hash)
    return batch, sim, obj, sim._parts[batch.topology.hash]


def _arrays(model):
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        try:
            value = getattr(model, name)
        except Exception:  # noqa: BLE001 - properties that are not arrays
            continue
        if isinstance(value, np.ndarray):
            out[name] = value
    return out


def test_the_kept_scene_compiles_the_model_of_the_text(setup):
    batch, sim, obj, parts = setup
    jobs = batch.jobs(DEEPSIMHO_V1)
    kept = ExactHandScene(DEEPSIMHO_V1, obj, parts, jobs[0].hand_verts)
    for job in jobs[1:]:  # a different hand every time: the kept scene must not keep the last one
        a = _arrays(build_scene(DEEPSIMHO_V1, obj, sim.part_meshes(job), job.gravity_mps2).compile())
        b = _arrays(kept.compile(job.hand_verts))
        assert a.keys() == b.keys() and len(a) > 100
        differ = [k for k in a if a[k].shape != b[k].shape or not np.array_equal(a[k], b[k])]
        assert differ == ["mesh_pathadr"]  # only where the text named the parts' files
        assert not np.array_equal(a["mesh_vert"], _arrays(kept.compile(jobs[0].hand_verts))["mesh_vert"])


def test_a_scene_that_cannot_compile_leaves_the_kept_one_usable(setup):
    batch, sim, obj, parts = setup
    jobs = batch.jobs(DEEPSIMHO_V1)
    kept = ExactHandScene(DEEPSIMHO_V1, obj, parts, jobs[0].hand_verts)
    bad = jobs[1].hand_verts.copy()
    bad[parts.vert_index[0]] = 0.0  # one part's vertices all at one point: no hull
    with pytest.raises(ValueError, match="hand_part_00"):
        kept.compile(bad)
    want = build_scene(DEEPSIMHO_V1, obj, sim.part_meshes(jobs[1]), None).compile()
    assert np.array_equal(kept.compile(jobs[1].hand_verts).mesh_vert, want.mesh_vert)
