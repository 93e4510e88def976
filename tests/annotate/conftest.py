"""A small rendered annotation sequence shared by the annotate tests (8 frames, 320 x 240, parts 1 and 6)."""

from pathlib import Path

import pytest
from annotate_helpers import SMALL

from partpose.annotate.example import LMO_MODELS


@pytest.fixture(scope="session")
def small_example():
    from partpose.annotate.example import make_example

    return make_example(SMALL, seed=3)


@pytest.fixture(scope="session")
def small_dir(small_example, tmp_path_factory) -> Path:
    from partpose.annotate.example import write_example

    return write_example(small_example, tmp_path_factory.mktemp("seq") / "seq", SMALL.depth_scale)


@pytest.fixture(scope="session")
def models_dir() -> Path:
    return LMO_MODELS
