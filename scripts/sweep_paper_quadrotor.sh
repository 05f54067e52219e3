#!/usr/bin/env bash
# The 200-run Monte Carlo sweep of the paper scene with quadrotors (scenes/sweep_paper_quadrotor.toml),
# with and without the body certificate.  Outputs: runs/sweep-paper-quadrotor-saar-quadrotor/ and
# runs/sweep-paper-quadrotor-saar-nobodyfilter-quadrotor/ (runs.csv, sweep.json, sweep.png); the
# aggregate in sweep.json counts the runs with contacts (runs_with_contacts, runs_with_floor_contacts)
# and gives the largest max_accel_error (max_accel_error_max).  Measured: 753 s with the certificate and
# 396 s without, --workers 1 each, at a load average of 4 to 5 on a shared 2-core machine.
# Extra arguments go to both sweeps, e.g. --workers 8, --runs 20 or --ray 127.0.0.1:6379.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
status=0
"$PY" -m saar_mj.sweep scenes/sweep_paper_quadrotor.toml --body-filter on \
  --out runs/sweep-paper-quadrotor-saar-quadrotor "$@" || status=$?
"$PY" -m saar_mj.sweep scenes/sweep_paper_quadrotor.toml --body-filter off \
  --out runs/sweep-paper-quadrotor-saar-nobodyfilter-quadrotor "$@" \
  || { rc=$?; [ "$status" -ne 0 ] || status=$rc; }
exit "$status"
