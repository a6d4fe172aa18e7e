import numpy as np
import pytest

from coalenv import PlatoonConfig
from coalenv.gains import SHIPPED_PATH, GainTable


@pytest.fixture(scope="session")
def paper_table() -> GainTable:
    return GainTable.load(SHIPPED_PATH, PlatoonConfig.paper())


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Never read or write the user's gain cache from the tests."""
    monkeypatch.setenv("COALENV_CACHE_DIR", str(tmp_path / "cache"))
