#!/usr/bin/env bash
# The project's test command (README, .ci/run): set up (idempotent), lint, run the tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --dev
.venv/bin/ruff check src tests benchmarks
.venv/bin/python -m pytest -q -m "not slow" "$@"
