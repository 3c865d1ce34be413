"""Stage `cache_latents`: a log set -> a latent cache (see docs/latent-cache.md).

Each rank encodes a disjoint set of log shards into the persistent checkpoint folder;
rank 0 merges them into the artifact.  A rerun after a kill reuses complete shards.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.program import Input, Param, Program, StageContext

PROGRAM = Program(
    name="cache_latents",
    output_kind="latent-cache",
    inputs={"logs": Input("log-set", "a folder of MCAP driving logs with a manifest")},
    params={
        "model": Param(str, "tiny", "model config whose sample sizes the cache follows",
                       choices=("tiny", "small", "paper")),
        "frame_height": Param(int, 0, "VAE frame height (0: the model config's)"),
        "frame_width": Param(int, 0, "VAE frame width (0: the model config's)"),
        "image_height": Param(int, 0, "VLM image height (0: the model config's)"),
        "image_width": Param(int, 0, "VLM image width (0: the model config's)"),
        "views": Param(int, 0, "camera views stored for the VLM, 1..3 (0: the model config's)"),
        "vae_path": Param(str, "", "local pretrained AutoencoderKLWan folder; empty: seeded random Wan2.2-style VAE"),
        "stride": Param(int, 1, "keep every n-th scene anchor of a log"),
        "logs_per_shard": Param(int, 1, "logs per shard (the unit of resume and of rank work)"),
        "encode_batch": Param(int, 4, "clips per VAE forward"),
        "device": Param(str, "auto", "where the VAE encodes: auto (this rank's GPU if any, else cpu), cpu, cuda"),
        "cpu_threads": Param(int, 1, "intra-op threads for CPU encoding; fixed so the cache bytes do not "
                             "depend on the machine"),
        "on_bad_log": Param(str, "skip", "a log that fails to read: skip it (recorded) or fail the stage",
                            choices=("skip", "fail")),
    },
    doc="Decode, resize and VAE-encode scenes of a log set into a memory-mapped latent cache.",
)

SHARD_DIR = "latent-shards"


LOG_SET_FILE = "log_set.json"


def find_logs(folder: Path) -> dict[str, Path]:
    """The logs of a log set, keyed by their path relative to it.

    The set's `log_set.json` lists them when present (each listed file must exist);
    otherwise every .mcap below the folder counts.
    """
    import json

    from pipeline.errors import UserError

    manifest = folder / LOG_SET_FILE
    if not manifest.is_file():
        return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*.mcap")) if p.is_file()}
    try:
        entries = json.loads(manifest.read_text())["logs"]
        names = [str(e["file"]) for e in entries]
    except (ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{manifest}: not a log-set manifest (needs logs[].file): {exc}") from None
    logs = {}
    for name in sorted(names):
        path = folder / name
        if not path.is_file():
            raise UserError(f"{manifest}: lists {name}, which is not in the log set")
        logs[name] = path
    return logs


def _device(choice: str) -> str:
    import torch

    from pipeline.errors import UserError

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda":
        if not torch.cuda.is_available():
            raise UserError("cache_latents.device: 'cuda' asked for, but no CUDA device is available")
        return "cuda"
    if choice != "cpu":
        raise UserError(f"cache_latents.device: {choice!r} is not one of ['auto', 'cpu', 'cuda']")
    return "cpu"


def main(ctx: StageContext) -> dict:
    from drive.cache.build import BuildConfig, SingleProcess, TorchDistributed, build_cache
    from drive.cache.contract import layout_for
    from drive.cache.frames import configure_threads

    configure_threads()
    p = ctx.params
    layout = layout_for(
        p["model"],
        frame_hw=(p["frame_height"], p["frame_width"]) if p["frame_height"] and p["frame_width"] else None,
        image_hw=(p["image_height"], p["image_width"]) if p["image_height"] and p["image_width"] else None,
        views=p["views"] or None,
    )
    config = BuildConfig(layout, vae_path=p["vae_path"], split_seed=ctx.seed, stride=p["stride"],
                         logs_per_shard=p["logs_per_shard"], encode_batch=p["encode_batch"],
                         on_bad_log=p["on_bad_log"], device=_device(p["device"]),
                         cpu_threads=p["cpu_threads"])
    logs_input = ctx.inputs["logs"]
    collective = TorchDistributed() if ctx.world_size > 1 else SingleProcess()
    summary = build_cache(find_logs(logs_input.path), ctx.out_dir, ctx.checkpoint_dir / SHARD_DIR, config,
                          input_digest=logs_input.digest, rank=ctx.rank, world_size=ctx.world_size,
                          collective=collective, local_rank=ctx.local_rank)
    return summary or {}
