#!/usr/bin/env bash
# Create .venv/ in the repository root and install the project (idempotent; re-run when pyproject.toml changes).
# Usage: tools/setup.sh [test]   ("test" also installs the test tools and the browser/Vulkan packages for
# the screenshot and browser tests when running as root on Debian).
set -euo pipefail
cd "$(dirname "$0")/.."
want="${1:-run}"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$py" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || { echo "setup: Python >= 3.10 is required" >&2; exit 1; }
  "$py" -m venv .venv
fi
stamp=".venv/.installed-$want-$(sha1sum pyproject.toml | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # the CPU build of torch first: a looser requirement would pull a multi-GB CUDA build
  .venv/bin/python -m pip install -q "torch==2.13.0" || .venv/bin/python -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
  if [ "$want" = test ]; then
    .venv/bin/python -m pip install -q -e ".[test]"
  else
    .venv/bin/python -m pip install -q -e .
  fi
  touch "$stamp"
fi
if [ "$want" = run ]; then
  bash tools/warm.sh  # numba's kernels and the ONNX graphs built here, not inside the first run
fi
if [ "$want" = test ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  missing=()
  [ -x /usr/bin/chromium ] || missing+=(chromium)
  dpkg -s mesa-vulkan-drivers >/dev/null 2>&1 || missing+=(mesa-vulkan-drivers)
  if [ ${#missing[@]} -gt 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null) \
      || echo "setup: could not install ${missing[*]}; the browser/screenshot tests will be skipped" >&2
  fi
fi
