import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "serve"))

from serve_helpers import camera_json, lmo_depth_bytes, lmo_image_bytes, mini_catalog  # noqa: E402,F401
