import sys
from pathlib import Path

# the shared fakes and fixtures of the estimator tests (pipeline_cases, reg_helpers, zoom_fakes), importable from the stage folders
sys.path.insert(0, str(Path(__file__).resolve().parent))
