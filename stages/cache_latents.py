"""Stage `cache_latents`: a log set -> a latent cache (see docs/latent-cache.md).

Each rank encodes a disjoint set of log shards into the persistent checkpoint folder;
rank 0 merges them into the artifact and encodes every distinct instruction once with
the umT5 text encoder (the DiT's cross-attention features).  A rerun after a kill
reuses complete shards.
"""

from __future__ import annotations

import time

from base.sample import CONFIG_NAMES
from pipeline.program import Input, Param, Program, StageContext, need_folder

PROGRAM = Program(
    name="cache_latents",
    output_kind="latent-cache",
    inputs={"logs": Input("log-set", "a folder of MCAP driving logs with a manifest")},
    params={
        "model": Param(str, "tiny", "model config whose sample sizes the cache follows", choices=CONFIG_NAMES),
        "frame_height": Param(int, 0, "VAE frame height (0: the model config's)"),
        "frame_width": Param(int, 0, "VAE frame width (0: the model config's)"),
        "image_height": Param(int, 0, "VLM image height (0: the model config's)"),
        "image_width": Param(int, 0, "VLM image width (0: the model config's)"),
        "views": Param(int, 0, "camera views stored for the VLM, 1..3 (0: the model config's)"),
        "vae_path": Param(str, "", "local pretrained AutoencoderKLWan folder; empty: seeded random Wan2.2-style VAE"),
        "text_encoder_path": Param(
            str,
            "",
            "local pretrained umT5 folder (a diffusers Wan2.2 folder with "
            "text_encoder/ and tokenizer/, or a text_encoder folder); empty: seeded "
            "random umT5 with a byte-level tokenizer",
        ),
        "text_len": Param(
            int,
            0,
            "umT5 tokens per instruction, padded with zero features (0: the model "
            "config's: 512 for paper, 64 for tiny and small)",
        ),
        "stride": Param(int, 1, "keep every n-th scene anchor of a log"),
        "logs_per_shard": Param(int, 1, "logs per shard (the unit of resume and of rank work)"),
        "encode_batch": Param(int, 4, "clips per VAE forward"),
        "device": Param(str, "auto", "where the VAE encodes: auto (this rank's GPU if any, else cpu), cpu, cuda"),
        "cpu_threads": Param(
            int, 1, "intra-op threads for CPU encoding; fixed so the cache bytes do not depend on the machine"
        ),
        "on_bad_log": Param(
            str,
            "skip",
            "a log that fails the log contract: skip it (recorded) or fail the stage",
            choices=("skip", "fail"),
        ),
        "max_skipped": Param(
            str,
            "any",
            "most logs that may be skipped: a count ('0', '2'), a percentage "
            "of the logs ('25%') or 'any' (any number short of all)",
        ),
        "splits": Param(list, ["train", "val", "test"], "scene splits to cache (by log); each must come out non-empty"),
    },
    doc="Decode, resize and VAE-encode scenes of a log set into a memory-mapped latent cache.",
    preflight=lambda p: (
        need_folder("vae_path", p["vae_path"]) + need_folder("text_encoder_path", p["text_encoder_path"])
    ),
)

SHARD_DIR = "latent-shards"


def writes_samples(p: dict):
    """The sample contract the cache is built with: the model config's (`base.sample.SAMPLES`,
    the very object `ModelConfig.data` is and its training stages read), with the sizes the
    params override.  No import of model/ here: it would put the networks' code into this
    stage's code version.  tests/layers/test_spec_contracts.py checks every built-in spec's
    readers against it."""
    from base.sample import sample_contract

    return sample_contract(p["model"]).resized(
        frame_hw=(p["frame_height"], p["frame_width"]) if p["frame_height"] and p["frame_width"] else None,
        image_hw=(p["image_height"], p["image_width"]) if p["image_height"] and p["image_width"] else None,
        views=p["views"] or None,
        text_len=p["text_len"] or None,
    )


def main(ctx: StageContext) -> dict:
    from base.device import pick_device
    from base.ranks import Ranks
    from drive.cache.build import BuildConfig, build_cache
    from drive.cache.frames import configure_threads
    from drive.logs.logset import open_log_set

    configure_threads()
    p = ctx.params
    layout = writes_samples(p)
    config = BuildConfig(
        layout,
        vae_path=p["vae_path"],
        text_encoder_path=p["text_encoder_path"],
        split_seed=ctx.seed,
        stride=p["stride"],
        logs_per_shard=p["logs_per_shard"],
        encode_batch=p["encode_batch"],
        on_bad_log=p["on_bad_log"],
        device=pick_device(p["device"], ctx.local_rank, "cache_latents.device").type,
        cpu_threads=p["cpu_threads"],
        splits=tuple(str(s) for s in p["splits"]),
        required_splits=tuple(str(s) for s in p["splits"]),
        max_skipped=p["max_skipped"],
    )
    logs_input = ctx.inputs["logs"]
    log_set = open_log_set(logs_input.path)  # every rank: a bad set fails before any work
    start = time.perf_counter()
    summary = build_cache(
        log_set,
        ctx.out_dir,
        ctx.checkpoint_dir / SHARD_DIR,
        config,
        input_digest=logs_input.digest,
        rank=ctx.rank,
        world_size=ctx.world_size,
        ranks=Ranks(ctx.world_size),
        echo=ctx.log,
        progress=lambda done, total: ctx.progress(done, total, "shards"),
        local_rank=ctx.local_rank,
    )
    if not summary:
        return {}
    wall = time.perf_counter() - start  # rank 0's, merge included: every rank builds at once
    samples = summary["samples"]
    summary["throughput"] = {"samples_per_s": round(samples / wall, 3) if wall > 0 else 0.0, "wall_s": round(wall, 3)}
    return summary
