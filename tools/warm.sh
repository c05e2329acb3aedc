#!/usr/bin/env bash
# Fill the caches a first run would otherwise fill inside itself: numba's compiled kernels (core/__pycache__) and
# the shipped generator's ONNX graphs (~/.cache/coplanner_viz/graphs). One short refine episode in reactive mode
# and two headless debugger ticks reach every kernel the debugger's and `simulate`'s first ticks use: ~30 CPU-s once
# (a cold first tick costs ~20).
# Also the bytecode of the project's own modules, as pip writes it for an installed package (an editable install
# has none: with PYTHONDONTWRITEBYTECODE set, every start compiled them again, ~0.15-0.25 s).
# Runs again only after core/ or coplanner_viz/ change. tools/setup.sh runs it; a failure only warns.
set -euo pipefail
cd "$(dirname "$0")/.."
stamp=".venv/.warm-$(find core coplanner_viz -type f \( -name '*.py' -o -path 'core/checkpoints/*' \) -print0 | sort -z | xargs -0 cat | sha1sum | cut -c1-12)"
[ -f "$stamp" ] && exit 0
echo "setup: compiling the numba kernels and exporting the generator's graphs (once, ~30 s)" >&2
.venv/bin/python -m compileall -q core coplanner_viz >/dev/null || echo "setup: bytecode not written" >&2
rrd="$(mktemp --suffix=.rrd)"
if OMP_NUM_THREADS=1 .venv/bin/python -m coplanner_viz simulate scenarios/merge.json --ticks 2 --planner coplanner-refine \
  --mode r --json >/dev/null &&
  OMP_NUM_THREADS=1 .venv/bin/python -m coplanner_viz run scenarios/merge.json --headless --ticks 2 --save "$rrd" \
    >/dev/null 2>&1; then  # the debugger's own kernels (the denoising states' world xy)
  rm -f .venv/.warm-*
  touch "$stamp"
else
  echo "setup: warm-up failed; the first run compiles instead" >&2
fi
rm -f "$rrd"
