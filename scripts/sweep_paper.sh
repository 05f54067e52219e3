#!/usr/bin/env bash
# The 200-run Monte Carlo sweep of the paper scene (scenes/sweep_paper.toml), with and without
# the CBF.  Outputs: runs/sweep-paper-saar-pointmass/ and runs/sweep-paper-saar-nocbf-pointmass/
# (runs.csv, sweep.json, sweep.png).  About 6 minutes per sweep on 2 cores.
# Extra arguments go to both sweeps, e.g. --workers 8, --runs 20 or --ray 127.0.0.1:6379.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
status=0
"$PY" -m saar_mj.sweep scenes/sweep_paper.toml --out runs/sweep-paper-saar-pointmass "$@" || status=$?
"$PY" -m saar_mj.sweep scenes/sweep_paper.toml --no-cbf --out runs/sweep-paper-saar-nocbf-pointmass "$@" \
  || { rc=$?; [ "$status" -ne 0 ] || status=$rc; }
exit "$status"
