#!/usr/bin/env bash
# Set up (if needed) and run the embedded default pipeline end to end on this machine.
set -euo pipefail
cd "$(dirname "$0")/.."
bash ops/setup.sh
exec .venv/bin/brainwam run "${SPEC:-tiny}" "$@"
