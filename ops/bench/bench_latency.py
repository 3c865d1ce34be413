"""Benchmark: planning latency of a random-weight model of a named config.

    python -m ops.bench.bench_latency --config small [--threads 1] [--repeats 30] [--warmup 3]
        [--report DIR] [--out DIR] [--json]

The measurement of the `bench_latency` stage (`model.latency.benchmark`, described in
stages/bench_latency.py) without a trained checkpoint or a pipeline run: the model is
built from the config with seed 0.  Prints the stage's latency.md table (or, with
--json, the whole record) and writes latency.json/.md/.png to --out (default: a
temporary folder), joined with an eval report's scores when --report names one.
"""

from __future__ import annotations

import argparse
import json
import sys

from base.sample import CONFIG_NAMES
from base.timing import MIN_PAIRS


def main(argv: list[str] | None = None) -> int:
    """Benchmark a random-weight model of a named config and print the table (and JSON)."""
    import tempfile
    from pathlib import Path

    import torch

    import model as model_pkg
    from base.device import pick_device
    from base.errors import UserError
    from drive.report.summary import read_report
    from model.latency import BenchConfig, benchmark
    from stages.bench_latency import write_outputs

    ap = argparse.ArgumentParser(prog="python -m ops.bench.bench_latency")
    ap.add_argument("--config", default="small", choices=CONFIG_NAMES)
    ap.add_argument("--variant", default="brainwam")
    ap.add_argument("--video-steps", default="0,1,2,3")
    ap.add_argument("--action-steps", type=int, default=3)
    ap.add_argument("--joint-steps", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=3, help="untimed interleaved rounds")
    ap.add_argument("--repeats", type=int, default=MIN_PAIRS, help="timed interleaved rounds (pairs)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--report", help="an eval report folder or report.json to join")
    ap.add_argument("--out", help="folder for latency.json/.md/.png (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    try:
        if args.threads:
            torch.set_num_threads(args.threads)
        device = pick_device(args.device, 0, "--device")
        ks = tuple(int(k) for k in args.video_steps.split(",") if k.strip())
        cfg = BenchConfig(
            ks, args.action_steps, True, args.joint_steps, args.batch_size, args.warmup, args.repeats, args.dtype
        )
        net = model_pkg.build(args.config, variant=args.variant, seed=0, device=device)
        report = read_report(args.report) if args.report else None
        bench = benchmark(net, cfg, device)
        out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-latency-"))
        md = write_outputs(out, bench, report)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(bench, indent=2) if args.json else md)
    print(f"written: {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
