"""Planning latency of a network, paired and interleaved, against its floor and the matmul
peak: what the `bench_latency` stage and the benchmark scripts measure.

Timed: the async schedule for each video-step count and the joint schedule (video and
actions denoised together at every one of `joint_steps` steps), each with feature caching
and with every backbone recomputed at every step; beside them, in the same run, the pieces
no schedule can avoid, each alone (one WAM backbone pass, the VLM prefix, one action step
against cached features: `model.sampler.plan_pieces`) and a PEAK_N^3 matmul (the peak the
hardware gives at this thread count and dtype).  Every call is timed with
`base.timing.paired`, so a ratio is the median of per-round ratios with its spread.
"""

from __future__ import annotations

from dataclasses import dataclass

from base.timing import MIN_PAIRS

PEAK_N = 1024  # the matmul that measures the peak: PEAK_N^3 multiply-adds
GOAL_FLOOR = 1.05  # latency / floor, every cached async k
GOAL_PEAK = 0.30  # planning FLOP/s over the matmul peak, for PEAK_GOAL_CONFIG at the eval's batch
PEAK_GOAL_CONFIG, PEAK_GOAL_BATCH = "small", 8  # tiny's widths are too small for a matmul-peak goal


def peak_goal(config: str, batch_size: int) -> float | None:
    """The planning goal over the matmul peak where one is set (`small`, batch >= 8), else None."""
    return GOAL_PEAK if config == PEAK_GOAL_CONFIG and batch_size >= PEAK_GOAL_BATCH else None


@dataclass(frozen=True)
class BenchConfig:
    video_steps: tuple[int, ...] = (0, 1, 2, 3)
    action_steps: int = 3
    joint: bool = True
    joint_steps: int = 10
    batch_size: int = 1
    warmup: int = 3
    repeats: int = 30
    dtype: str = "float32"
    seed: int = 0

    def check(self) -> None:
        from base.errors import UserError

        if self.action_steps < 1:
            raise UserError(f"bench_latency.action_steps: must be >= 1, got {self.action_steps}")
        for name in ("batch_size", "repeats", "joint_steps"):
            if getattr(self, name) < 1:
                raise UserError(f"bench_latency.{name}: must be >= 1, got {getattr(self, name)}")
        if self.warmup < 0:
            raise UserError(f"bench_latency.warmup: must be >= 0, got {self.warmup}")
        if not self.video_steps:
            raise UserError("bench_latency.video_steps: empty list")
        for k in self.video_steps:
            if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= self.action_steps:
                raise UserError(f"bench_latency.video_steps: {k!r} is not an integer in 0..{self.action_steps}")


def percentile(values: list[float], q: float) -> float:
    """Linear-interpolated percentile of a non-empty list."""
    from base.timing import quantile

    return quantile(values, q / 100.0)


def peak_memory_mb(device) -> tuple[str, float]:
    import resource

    import torch

    if device.type == "cuda":
        return "cuda_max_allocated", torch.cuda.max_memory_allocated(device) / 2**20
    # ru_maxrss is in KiB on Linux: the process's peak, which never goes down.
    return "process_peak_rss", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def settings(cfg: BenchConfig) -> list[tuple[str, int, bool]]:
    out = [("async", k, cache) for k in cfg.video_steps for cache in (True, False)]
    if cfg.joint:
        out += [("joint", cfg.joint_steps, cache) for cache in (True, False)]
    return out


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo (no subprocess, unlike platform.processor()),
    else the machine type."""
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def setting_name(schedule: str, k: int, cache: bool) -> str:
    return f"{schedule}@{k}/{'cached' if cache else 'recomputed'}"


def _scaled(values: list[float], c: float) -> dict:
    from base.timing import Spread

    return Spread.of([v * c for v in values]).as_dict()


def _against_floor(res, name: str, other: str, vp: float, pp: float, n: int, flops: int | None, mm_flops: int) -> dict:
    """Per round: the floor (vp WAM passes + pp prefixes + n expert steps timed in that
    round), latency / floor, the ratio to the other-cache twin, the fraction of the peak."""
    t = res.times
    zero = [0.0] * res.pairs
    w, p, e = t.get("piece/wam_pass", zero), t.get("piece/vlm_prefix", zero), t["piece/expert_step"]
    floors = [vp * a + pp * b + n * c for a, b, c in zip(w, p, e)]
    return {
        "floors": floors,
        "vs_other_cache": res.ratio(name, other).as_dict(),
        "latency_over_floor": res.ratio_to(name, lambda i: floors[i]).as_dict(),
        "peak_fraction": None if flops is None else _scaled(res.ratios("peak/matmul", name), flops / mm_flops),
    }


def _cpu_figures(
    cpu, name: str, other: str, vp: float, pp: float, n: int, flops: int | None, mm_flops: int, per_sample: float
) -> dict:
    f = _against_floor(cpu, name, other, vp, pp, n, flops, mm_flops)
    return {
        "p50_ms": cpu.median(name) * per_sample,
        "times_ms": [x * per_sample for x in cpu.times[name]],
        "vs_other_cache": f["vs_other_cache"],
        "latency_over_floor": f["latency_over_floor"],
        "peak_fraction": f["peak_fraction"],
    }


def benchmark(net, cfg: BenchConfig, device) -> dict:
    """Time every setting, the floor pieces and a matmul peak on one random batch of the
    model's shapes, all in one paired, interleaved run; returns the latency record."""
    import time

    import torch

    from base.device import autocast
    from base.timing import paired, usable_cores
    from model import random_batch
    from model.counters import count_flops
    from model.sampler import plan_pieces

    cfg.check()
    batch = random_batch(net.cfg, cfg.batch_size, torch.Generator().manual_seed(cfg.seed), with_target=False)
    batch = {k: v.to(device) for k, v in batch.items()}
    net.eval()

    def under(fn):
        def run():
            with torch.no_grad(), autocast(device, cfg.dtype):
                return fn()

        return run

    calls = {}
    for schedule, k, cache in settings(cfg):

        def plan(schedule=schedule, k=k, cache=cache):
            gen = torch.Generator().manual_seed(cfg.seed)
            if schedule == "joint":
                return net.joint(batch, steps=cfg.joint_steps, cache=cache, generator=gen)
            return net.plan(batch, video_steps=k, action_steps=cfg.action_steps, cache=cache, generator=gen)

        calls[setting_name(schedule, k, cache)] = under(plan)
    pieces = under(
        lambda: plan_pieces(
            net, batch, action_steps=cfg.action_steps, generator=torch.Generator().manual_seed(cfg.seed)
        )
    )()
    for name, fn in pieces.items():
        calls[f"piece/{name}"] = under(fn)
    mm_gen = torch.Generator().manual_seed(cfg.seed)
    mm_a, mm_b = (torch.randn(PEAK_N, PEAK_N, generator=mm_gen).to(device) for _ in range(2))
    calls["peak/matmul"] = under(lambda: torch.mm(mm_a, mm_b))

    # Untimed, one call each: what it runs (layer counter, peak memory) and, for the cached
    # settings, the pieces and the matmul (the figures the FLOP/s columns need), its FLOPs.
    # FlopCounterMode's dispatch costs ~10x the call, so the recomputed ones go without.
    facts = {}
    for name, fn in calls.items():
        net.counter.reset()
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        flops = None
        if name.endswith("/recomputed"):
            fn()
        else:
            _, flops, _ = count_flops(fn)
        counts = dict(net.counter)
        mem_kind, mem = peak_memory_mb(device)
        facts[name] = {"counts": counts, "flops": flops, "mem": mem, "mem_kind": mem_kind}

    cuda = device.type == "cuda"
    sync = (lambda: torch.cuda.synchronize(device)) if cuda else None
    # On the CPU this process's CPU time is read beside the wall clock: it leaves out the
    # time spent waiting for a core, so its ratios hold on a loaded machine (the latency
    # itself is the wall clock). On a GPU it means nothing.
    res = paired(calls, pairs=cfg.repeats, warmup=cfg.warmup, sync=sync, cpu_clock=None if cuda else time.process_time)
    cpu = None if cuda else res.cpu()
    per_sample = 1e3 / cfg.batch_size  # seconds per call -> ms per sample
    t = res.times
    mm_flops = facts["peak/matmul"]["flops"]
    vcfg, qcfg = net.cfg.video, net.cfg.vlm
    rows = []
    for schedule, k, cache in settings(cfg):
        name = setting_name(schedule, k, cache)
        f = facts[name]
        times = [x * per_sample for x in t[name]]
        vp = f["counts"].get("video_layer", 0) / vcfg.num_layers
        pp = f["counts"].get("vlm_layer", 0) / qcfg.num_layers
        n = k if schedule == "joint" else cfg.action_steps
        other = setting_name(schedule, k, not cache)
        wall = _against_floor(res, name, other, vp, pp, n, f["flops"], mm_flops)
        rows.append(
            {
                "schedule": schedule,
                "video_steps": k,
                "action_steps": n,
                "cache": cache,
                "p50_ms": percentile(times, 50),
                "p90_ms": percentile(times, 90),
                "mean_ms": sum(times) / len(times),
                "min_ms": min(times),
                "times_ms": times,
                "video_backbone_passes": vp,
                "vlm_backbone_passes": pp,
                "layer_counts": f["counts"],
                "peak_memory_mb": f["mem"],
                "peak_memory_kind": f["mem_kind"],
                # paired: this setting over its cached / recomputed twin, round by round
                "vs_other_cache": wall["vs_other_cache"],
                "floor_ms": percentile([x * per_sample for x in wall["floors"]], 50),
                "latency_over_floor": wall["latency_over_floor"],
                "flops": f["flops"],
                "gflop_per_s": None if f["flops"] is None else f["flops"] / res.median(name) / 1e9,
                "peak_fraction": wall["peak_fraction"],
                # the same ratios on CPU time (None on a GPU)
                "cpu_time": None
                if cpu is None
                else _cpu_figures(cpu, name, other, vp, pp, n, f["flops"], mm_flops, per_sample),
            }
        )
    piece_rows = {
        name.split("/", 1)[1]: {
            "p50_ms": res.median(name) * per_sample,
            "min_ms": res.min(name) * per_sample,
            "times_ms": [x * per_sample for x in t[name]],
            "flops": facts[name]["flops"],
            "layer_counts": facts[name]["counts"],
            "cpu_p50_ms": None if cpu is None else cpu.median(name) * per_sample,
            "cpu_times_ms": None if cpu is None else [x * per_sample for x in cpu.times[name]],
        }
        for name in calls
        if name.startswith("piece/")
    }
    load = res.load
    return {
        "format": "brainwam-latency",
        "version": 2,
        "config": net.cfg.name,
        "variant": net.variant,
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({cpu_name()})",
        "dtype": cfg.dtype,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        # Other processes on the machine disturb CPU timings: the 1-minute load says how much
        # (the higher of the readings before and after the timed rounds).
        "load_avg_1min": load.load_1min,
        "cores": usable_cores(),
        "load_overloaded": load.overloaded,
        "batch_size": cfg.batch_size,
        "warmup": cfg.warmup,
        "repeats": cfg.repeats,
        "action_steps": cfg.action_steps,
        "timer": "wall_clock+cuda_sync" if cuda else "wall_clock",
        "cpu_clock": None if cuda else "process_time",  # read beside the timer: each row's `cpu_time`
        "timing": {
            "method": "paired",
            "order": res.order,
            "pairs": res.pairs,
            "warmup": res.warmup,
            "variants": res.names,
            "load_before": res.load_before.as_dict(),
            "load_after": res.load_after.as_dict(),
            "min_pairs": MIN_PAIRS,
        },
        "pieces": piece_rows,
        "peak": {
            "what": f"{PEAK_N}^3 matmul ({cfg.dtype}, {torch.get_num_threads()} threads)",
            "flops": mm_flops,
            "p50_ms": res.median("peak/matmul") * 1e3,
            "min_ms": res.min("peak/matmul") * 1e3,
            "gflop_per_s": mm_flops / res.median("peak/matmul") / 1e9,
            "best_gflop_per_s": mm_flops / res.min("peak/matmul") / 1e9,
            "cpu_gflop_per_s": None if cpu is None else mm_flops / cpu.median("peak/matmul") / 1e9,
        },
        "goals": {
            "latency_over_floor_max": GOAL_FLOOR,
            "peak_fraction_min": peak_goal(net.cfg.name, cfg.batch_size),
            "peak_fraction_set_for": f">= {100 * GOAL_PEAK:.0f} % for `{PEAK_GOAL_CONFIG}` at batch >= {PEAK_GOAL_BATCH}",
        },
        "rows": rows,
    }
