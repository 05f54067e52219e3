#!/usr/bin/env bash
# One-shot set-up on a fresh Debian machine with Python >= 3.11: the OSMesa system library for
# offscreen rendering and, where they are missing, a C compiler and the Python headers (the run's
# kernels are built ahead of time into extension modules with them), then a virtual environment in
# .venv with saar-mj and its test extras, and its compiled kernels.
# Safe to run again: it skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
need_apt=()
for pkg in libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
command -v cc >/dev/null 2>&1 || command -v gcc >/dev/null 2>&1 || need_apt+=(gcc)
"$PYTHON" -c 'import os, sys, sysconfig; sys.exit(not os.path.isfile(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
  || need_apt+=(python3-dev)
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "setup: installing ${need_apt[*]} with apt-get" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q -e ".[test]"
# Byte-compile the package as pip does for a regular install: an editable one is compiled at its
# first import, and never kept where PYTHONDONTWRITEBYTECODE is set, so every run would compile
# saar_mj's sources again (0.1 s of a run's start-up at a load near 5).
.venv/bin/python -m compileall -q saar_mj >/dev/null
# Compile the numba kernels and build the run's kernels ahead of time now, where waiting is expected,
# rather than in the first run (minutes, in as many worker processes as there are cores; a moment
# when they are there already).
echo "setup: compiling the kernels (once per install)" >&2
.venv/bin/saar-mj compile >&2
echo "setup: ready (.venv)" >&2
