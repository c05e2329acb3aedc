#!/usr/bin/env bash
# The test suite: set up .venv with the test tools, lint and format-check with ruff, then pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh test
.venv/bin/ruff check .
.venv/bin/ruff format --check .
export XDG_CONFIG_HOME="${XDG_CONFIG_HOME:-$(mktemp -d)}" XDG_DATA_HOME="${XDG_DATA_HOME:-$(mktemp -d)}"
exec .venv/bin/python -m pytest "$@"
