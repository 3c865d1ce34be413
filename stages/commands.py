"""The domain's commands of the `brainwam` CLI (registered in pyproject.toml under
`brainwam.commands`): `world generate` and `params`."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from base.sample import CONFIG_NAMES
from pipeline.site import Command


def _world_arguments(p: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="world_command", required=True, parser_class=type(p))
    w = sub.add_parser("generate", parents=[common], help="write synthetic MCAP logs")
    w.add_argument("--out", type=Path, required=True)
    w.add_argument("--logs", type=int, default=8)
    w.add_argument("--seconds", type=float, default=20.0)
    w.add_argument("--seed", type=int, default=0)
    w.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="processes generating logs in parallel (default: one per core)",
    )


def _world(args: argparse.Namespace) -> int:
    from drive.world import generate  # the world's imports wait until it is asked for

    manifest = generate(args.out, logs=args.logs, seconds=args.seconds, seed=args.seed, workers=args.workers)
    print(f"wrote {len(manifest['logs'])} logs to {args.out} (log_set.json lists them)")
    return 0


def _params_arguments(p: argparse.ArgumentParser, _common: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="paper", choices=CONFIG_NAMES)
    p.add_argument("--json", action="store_true")


def _params(args: argparse.Namespace) -> int:
    from model.params import param_counts  # torch, only for this command

    counts = param_counts(args.model)
    if args.json:
        print(json.dumps(counts, indent=2))
    else:
        for name, n in counts.items():
            print(f"{name:<22} {n:>15,d}  ({n / 1e6:,.1f}M)")
    return 0


WORLD = Command("the synthetic driving world", _world_arguments, _world)
PARAMS = Command("parameter counts per module", _params_arguments, _params)
