"""The sample contract holds across every built-in spec before any stage runs.

For every spec in stages/specs/ (new ones included) and every edge along which samples
travel — a stage that writes a latent cache, a stage that reads it (the training stages,
the evaluation) — the contract the producer writes equals the one the consumer reads, at
the spec's own params (model name, size overrides, matrix expansions).  The contracts
come from the programs themselves, the same functions their `main` uses:
`writes_samples(params)` for a producer, `reads_samples(params)` for a consumer, or
`SAMPLES_FROM_INPUT = NAME` for one that reads the samples of the model behind input NAME
(eval_async), or `SAMPLES_FROM_CACHE = True` for one that takes its sizes from the cache
(train_ego_mlp).  Shapes only (base/sample.py): nothing is built, read or allocated, so
the paper's dims cost what the tiny ones do.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SPEC_FILES = sorted((ROOT / "stages" / "specs").glob("*.toml"))
SAMPLES = "latent-cache"  # the artifact kind that carries samples
ANY = "any"  # a consumer that takes its sizes from the cache


def bound_stages(spec: Path, overrides: list[str] | None = None) -> dict:
    """The spec bound to its programs as the engine binds it (params resolved, inputs linked)."""
    from pipeline.bind import bind
    from pipeline.spec import load_spec

    return bind(load_spec(str(spec), overrides))


def _module(stage):
    return importlib.import_module(stage.module)


def writes(stage):
    """The contract a sample-writing stage writes, from its program's `writes_samples`."""
    fn = getattr(_module(stage), "writes_samples", None)
    assert fn is not None, f"program {stage.program.name} writes a {SAMPLES} but has no writes_samples(params)"
    return fn(stage.params)


def reads(stage, bound: dict):
    """The contract a sample-reading stage reads (ANY: it adapts; None: behind a pinned input)."""
    module = _module(stage)
    if hasattr(module, "reads_samples"):
        return module.reads_samples(stage.params)
    follow = getattr(module, "SAMPLES_FROM_INPUT", None)
    if follow is not None:
        up = stage.upstream.get(follow)
        return None if up is None else reads(bound[up], bound)
    if getattr(module, "SAMPLES_FROM_CACHE", False):
        return ANY
    raise AssertionError(
        f"program {stage.program.name} reads a {SAMPLES} but declares no sample contract "
        "(reads_samples, SAMPLES_FROM_INPUT or SAMPLES_FROM_CACHE)"
    )


def sample_edges(bound: dict) -> list[tuple[str, str, str, object, object]]:
    """(producer, consumer, input, written, read) for every edge that carries samples."""
    edges = []
    for name, stage in bound.items():
        for input_name, up in stage.upstream.items():
            if bound[up].program.output_kind == SAMPLES:
                edges.append((up, name, input_name, writes(bound[up]), reads(stage, bound)))
    return edges


def mismatches(spec: Path, overrides: list[str] | None = None) -> list[str]:
    out = []
    for up, name, input_name, written, read in sample_edges(bound_stages(spec, overrides)):
        if read is ANY or read is None or read == written:
            continue
        diff = "; ".join(written.differences(read))
        out.append(f"{spec.name}: stages.{name}.inputs.{input_name} reads what stages.{up} writes? {diff}")
    return out


def test_the_built_in_specs_are_found():
    assert {"tiny", "navsim", "ablations"} <= {p.stem for p in SPEC_FILES}


@pytest.mark.parametrize("spec", SPEC_FILES, ids=lambda p: p.stem)
def test_every_sample_edge_of_a_built_in_spec_agrees(spec):
    bound = bound_stages(spec)
    producers = [n for n, s in bound.items() if s.program.output_kind == SAMPLES]
    edges = sample_edges(bound)
    # a spec with a cache has readers of it, each of which is checked (or adapts by declaration)
    assert bool(producers) == bool(edges), (producers, edges)
    assert not mismatches(spec), "\n".join(mismatches(spec))


def test_the_paper_recipe_is_checked_at_the_paper_dims():
    from model import get_config

    edges = sample_edges(bound_stages(ROOT / "stages" / "specs" / "navsim.toml"))
    readers = {name for _, name, _, _, read in edges if read is not ANY}
    assert {"train_wam", "train_vla", "train_coord", "eval_async"} <= readers
    for _, _, _, written, read in edges:
        assert written is get_config("paper").data
        assert read is ANY or read is written
    assert (written.frame_hw, written.image_hw, written.num_views, written.text_len) == (
        (704, 1280),
        (448, 800),
        3,
        512,
    )


NAVSIM = ROOT / "stages" / "specs" / "navsim.toml"
SMALLER = (384, 768)  # another image size that fits Qwen3-VL's 32-px rule


def test_a_cache_image_size_changed_in_the_spec_fails():
    found = mismatches(NAVSIM, ["cache_latents.image_height=384", "cache_latents.image_width=768"])
    assert found and all("image_hw: (384, 768) vs (448, 800)" in m for m in found), found
    assert {m.split(".inputs.")[0].rsplit(".", 1)[1] for m in found} == {
        "train_wam",
        "train_vla",
        "train_coord",
        "eval_async",
    }


def test_the_writers_image_size_changed_fails(monkeypatch):
    import stages.cache_latents as cache_latents

    original = cache_latents.writes_samples
    monkeypatch.setattr(cache_latents, "writes_samples", lambda p: dataclasses.replace(original(p), image_hw=SMALLER))
    found = mismatches(NAVSIM)
    assert found and all("image_hw: (384, 768) vs (448, 800)" in m for m in found), found


def test_the_readers_image_size_changed_fails(monkeypatch):
    import tasks.params as training_params

    original = training_params.stage_config

    def smaller(p, variant):
        cfg = original(p, variant)
        return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, image_hw=SMALLER))

    monkeypatch.setattr(training_params, "stage_config", smaller)
    found = mismatches(NAVSIM)
    assert len(found) == 4 and all("image_hw: (448, 800) vs (384, 768)" in m for m in found), found


@pytest.mark.parametrize("config", ["tiny", "small", "paper"])
def test_a_configs_batch_spec_and_its_cache_layout_are_the_same_object(config):
    """What the model checks a batch against (`batch_spec`) is the very object the latent
    cache for that config is built with, and what each training stage reads."""
    import stages.cache_latents as cache_latents
    import stages.train_coord as train_coord
    import stages.train_vla as train_vla
    import stages.train_wam as train_wam
    from model import batch_spec, get_config

    layout = cache_latents.writes_samples(cache_latents.PROGRAM.resolve_params({"model": config}, "cache"))
    assert batch_spec(get_config(config)) is layout
    for program in (train_wam, train_vla, train_coord):
        assert program.reads_samples(program.PROGRAM.resolve_params({"model": config}, "train")) is layout
