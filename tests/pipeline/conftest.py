from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

PLUGINS = Path(__file__).parent / "plugins"


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """A private copy of the test programs, registered through $BRAINWAM_PROGRAMS, so a
    test may edit their source without touching the repository."""
    root = tmp_path / "plugins"
    shutil.copytree(PLUGINS, root, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setenv("PYTHONPATH", f"{root}:{Path.cwd()}")
    monkeypatch.setenv("BRAINWAM_PROGRAMS", "t_echo=bwtest.echo,t_report=bwtest.report")
    monkeypatch.setenv("BRAINWAM_LOCAL_SLOTS", "4")  # the test stages mostly wait
    monkeypatch.syspath_prepend(str(root))
    for name in [m for m in sys.modules if m == "bwtest" or m.startswith("bwtest.")]:
        del sys.modules[name]
    return root / "bwtest"


def write_spec(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
