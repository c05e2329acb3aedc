#!/usr/bin/env bash
# The main job: set up .venv and run the visual debugger on scenarios/merge.json (extra args are passed on).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh run
exec .venv/bin/python -m coplanner_viz scenarios/merge.json "$@"
