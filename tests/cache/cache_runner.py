"""A cache build over fixture logs in its own process, so a test can kill it for real.

usage: cache_runner.py LOGS_DIR OUT_DIR SHARD_DIR [--die-at LOG] [--mode skip|fail]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cache_scenes import FixtureReader  # noqa: E402

from base.errors import UserError  # noqa: E402
from drive.cache.build import BuildConfig, build_cache  # noqa: E402
from drive.cache.frames import configure_threads  # noqa: E402
from model import get_config  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("shards", type=Path)
    ap.add_argument("--die-at")
    ap.add_argument("--mode", default="skip")
    args = ap.parse_args()
    configure_threads()
    logs = {p.name: p for p in sorted(args.logs.glob("*.mcap"))}
    try:
        summary = build_cache(
            logs,
            args.out,
            args.shards,
            BuildConfig(get_config("tiny").data, on_bad_log=args.mode),
            input_digest="fixture",
            reader=FixtureReader(die_at=args.die_at),
        )
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
