import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets the same session-wide decomposition cache, never the user's."""
    cache = tmp_path_factory.getbasetemp() / "deepsimho-cache"
    monkeypatch.setenv("DEEPSIMHO_CACHE_DIR", str(cache))
    yield


@pytest.fixture(scope="session")
def shared_pool(tmp_path_factory):
    """Two real local workers for the tests that only need labels from a pool (starting and stopping a
    pool's workers costs about 2 s; the tests about the pool itself start their own)."""
    os.environ.setdefault("DEEPSIMHO_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "deepsimho-cache"))
    from trainer.labels.pool import PoolOptions, SimPool

    with SimPool(PoolOptions(local_workers=2)) as pool:
        pool.wait_for_workers(2, 60)
        yield pool


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory, shared_pool):
    """A small synthetic data set, labelled by two real local workers (built once per test session)."""
    from protocol import DEEPSIMHO_V1
    from trainer.data.synth import generate
    from trainer.hand import load_hand

    out = tmp_path_factory.mktemp("synth")
    manifest = generate(out, 24, 0, 64, shared_pool, load_hand(), DEEPSIMHO_V1,
                        objects=["005_tomato_soup_can", "004_sugar_box", "061_foam_brick"])
    return out, manifest
