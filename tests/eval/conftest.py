import pytest
from tiny_bop_data import make_dataset


@pytest.fixture()
def tiny_bop(tmp_path):
    return make_dataset(tmp_path / "tiny")
