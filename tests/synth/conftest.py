import json
import shutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def two_parts(lmo_root, tmp_path_factory) -> Path:
    """A models folder with two small LM-O parts (ape 1, cat 6) to keep loading fast."""
    d = tmp_path_factory.mktemp("models")
    for o in (1, 6):
        shutil.copy(lmo_root / "models" / f"obj_{o:06d}.ply", d)
    info = json.loads((lmo_root / "models" / "models_info.json").read_text())
    (d / "models_info.json").write_text(json.dumps({k: info[k] for k in ("1", "6")}))
    return d
