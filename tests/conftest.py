from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo"


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    if not (LMO / "models").is_dir():
        pytest.skip("../shared/data/lmo not available")
    return LMO


@pytest.fixture(scope="session")
def lmo_catalog(lmo_root):
    from partpose.data.catalog import Catalog

    return Catalog.from_dir(lmo_root / "models")
