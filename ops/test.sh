#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. "No tests collected" is a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
bash ops/setup.sh || exit 1
# One worker per core, at most four: much of a process test is waiting (launches, Slurm).
# Tests that share a session fixture stay in one worker (tests/conftest.py).
.venv/bin/python -m pytest -q -n auto --maxprocesses 4 --dist loadgroup --no-loadscope-reorder --durations=25 "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
