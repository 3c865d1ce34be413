#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. "No tests collected" is a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
bash ops/setup.sh || exit 1
.venv/bin/python -m pytest -q "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"
