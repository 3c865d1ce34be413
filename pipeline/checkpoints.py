"""The engine's view of a stage's checkpoint folder (no torch needed).

The trainer writes `step-{N:09d}.partial/`, and once every rank has written, rank 0 puts
`COMMITTED.json` in it and renames it to `step-{N:09d}/`.  Only such folders count.
"""

from __future__ import annotations

import re
from pathlib import Path

STEP_RE = re.compile(r"^step-(\d{9})$")
COMMIT_MARKER = "COMMITTED.json"


def complete_steps(checkpoint_dir: Path) -> list[int]:
    try:
        entries = list(Path(checkpoint_dir).iterdir())
    except FileNotFoundError:
        return []
    steps = []
    for entry in entries:
        m = STEP_RE.match(entry.name)
        if m and (entry / COMMIT_MARKER).is_file():
            steps.append(int(m.group(1)))
    return sorted(steps)


def step_dir(checkpoint_dir: Path, step: int) -> Path:
    return Path(checkpoint_dir) / f"step-{step:09d}"
