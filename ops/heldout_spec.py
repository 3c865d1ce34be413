"""A spec with a second held-out world appended: the same generator under another seed
writes as many logs again, none of which the spec's stages train or choose on; their
latent and metric caches are built as the spec's own, and eval_async scores the spec's
exported weights on every scene of them (docs/eval.md, "A second held-out world").

    python -m ops.heldout_spec [--spec tiny] [--seed 1] [--ensemble 0.0,0.5] > heldout.toml
    brainwam run heldout.toml

The spec's own stages keep their fingerprints (a stage's fingerprint does not name the
pipeline), so run into the store of a finished run of the spec, only the new stages run.
The spec must have the `tiny` shape: world_generate, cache_latents, metric_cache,
train_coord, train_ego_mlp and eval_async.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import fields

from base.errors import SpecError
from pipeline.spec import Resources, load_spec, read_spec_text

NEEDED = ("world_generate", "cache_latents", "metric_cache", "train_coord", "train_ego_mlp", "eval_async")


def _toml(value) -> str:
    """A TOML value: JSON's spelling of strings, numbers, booleans and lists is TOML's."""
    return json.dumps(value)


def _table(values: dict) -> str:
    return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in values.items()) + " }"


def _resources(stage) -> str:
    """The `resources = ...` line of a mirrored stage: the fields the spec's stage sets."""
    default = Resources()
    changed = {f.name: getattr(stage.resources, f.name) for f in fields(Resources)}
    changed = {k: v for k, v in changed.items() if v != getattr(default, k)}
    return f"resources = {_table(changed)}\n" if changed else ""


def _stage(name: str, mirrors, **entries) -> str:
    """A `[stages.NAME]` table running `mirrors`'s program with `entries` (tables as inline
    tables), under the resources the spec gives `mirrors`."""
    lines = [f"[stages.{name}]", f"program = {_toml(mirrors.program)}"]
    lines += [f"{k} = {_table(v) if isinstance(v, dict) else _toml(v)}" for k, v in entries.items()]
    return "\n".join(lines) + "\n" + _resources(mirrors) + "\n"


def heldout_spec(spec: str, seed: int, ensemble: list[float]) -> str:
    """The TOML text of `spec` renamed, with the held-out world's four stages appended."""
    parsed = load_spec(spec)
    missing = [s for s in NEEDED if s not in parsed.stages]
    if missing:
        raise SpecError(f"{spec}: no stage {missing[0]!r}; a held-out world needs the stages {list(NEEDED)}")
    if seed == parsed.seed_of("world_generate"):
        raise SpecError(f"--seed {seed}: the spec's own world has that seed; pick another")
    stages = parsed.stages
    world, cache, ev = (stages[s].params for s in ("world_generate", "cache_latents", "eval_async"))
    _, text = read_spec_text(spec)
    text, renamed = re.subn(r'^name = "([^"]*)"', lambda m: f'name = "{m.group(1)}-heldout"', text, count=1, flags=re.M)
    if not renamed:
        raise SpecError(f"{spec}: no `name = ...` line in its [pipeline] table")
    world_params = {k: world[k] for k in ("logs", "seconds") if k in world}
    eval_params = {k: ev[k] for k in ("video_steps", "action_steps", "noise", "draws") if k in ev}
    eval_params |= {"split": "all", "temporal_ensemble": "${temporal_ensemble}", "plots": 0}
    block = (
        f"\n# A second held-out world (ops/heldout_spec.py): the same generator with seed {seed}; no\n"
        "# stage trains or chooses on it, and eval_async scores every one of its scenes.\n"
    )
    logs = {"logs": "world_heldout"}
    block += _stage("world_heldout", stages["world_generate"], seed=seed, params=world_params)
    block += _stage("cache_heldout", stages["cache_latents"], seed=seed, inputs=logs, params=dict(cache))
    splits = {"splits": ["train", "val", "test"]}
    block += _stage("metric_heldout", stages["metric_cache"], seed=seed, inputs=logs, params=splits)
    block += _stage(
        "eval_heldout",
        stages["eval_async"],
        matrix={"temporal_ensemble": ensemble},
        inputs={
            "model": "train_coord",
            "metric_cache": "metric_heldout",
            "latent_cache": "cache_heldout",
            "ego_mlp": "train_ego_mlp",
        },
        params=eval_params,
    )
    return text.rstrip("\n") + "\n" + block.rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="tiny", help="a built-in spec name or a spec file (default tiny)")
    ap.add_argument("--seed", type=int, default=1, help="the held-out world's seed (not the spec's own)")
    ap.add_argument("--ensemble", default="0.0", help="eval_async temporal_ensemble weights, comma-separated")
    args = ap.parse_args(argv)
    try:
        weights = [float(x) for x in args.ensemble.split(",") if x]
    except ValueError:
        ap.error(f"--ensemble: want numbers separated by commas, got {args.ensemble!r}")
    if not weights:
        ap.error("--ensemble: no weight given")
    try:
        print(heldout_spec(args.spec, args.seed, weights), end="")
    except SpecError as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
