from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Keep the on-disk cache of the NMPC constants inside the test session."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ETMPC_GYM_CACHE", str(tmp_path_factory.mktemp("etmpc_cache")))
    yield
    mp.undo()
