"""Paired, interleaved timing: the way every latency ratio we publish is measured.

Two timings taken minutes apart on a shared machine can say the opposite of the truth
(another job starts, the CPU clocks down).  So the variants are timed in rounds: each
round runs every variant once, back to back, so the i-th run of A and the i-th run of B
saw the same machine; the order inside a round rotates (AB, BA, AB, ...) so neither is
always first.  A ratio is then the median of the per-round ratios A_i / B_i, given with
its spread (quartiles and extremes), beside each variant's median and min.

    result = paired({"cached": plan_cached, "recomputed": plan_full}, pairs=30, warmup=3)
    result.median("cached"), result.min("cached")          # seconds
    result.ratio("cached", "recomputed").median             # < 1: cached is faster
    result.cpu().ratio("cached", "recomputed")             # the same on this process's CPU time
    load_note()                                            # the load average, with a warning

On a machine shared with other work, the wall clock also counts the time this process
waited for a core; its CPU time (`time.process_time`, read beside the wall clock) counts
only the work done, so a ratio of CPU times stays put while the load moves.  The CPU time
equals the latency only for a single-threaded CPU run (threads' times add up, and a GPU's
work is not on it): callers pass `cpu_clock=None` where it means nothing.

Pure Python: the clocks, the load average and a device sync are injectable, so the
arithmetic can be tested with a fake clock.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from base.errors import UserError

MIN_PAIRS = 30  # the fewest timed rounds a published ratio should rest on


def quantile(values: Sequence[float], q: float) -> float:
    """Linearly interpolated quantile (q in 0..1) of a non-empty sequence."""
    if not values:
        raise ValueError("quantile of an empty sequence")
    s = sorted(values)
    pos = (len(s) - 1) * q
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


@dataclass(frozen=True)
class Spread:
    """Order statistics of a non-empty sample: median, quartiles, extremes."""

    median: float
    q1: float
    q3: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> Spread:
        return cls(
            quantile(values, 0.5), quantile(values, 0.25), quantile(values, 0.75), min(values), max(values), len(values)
        )

    def text(self, digits: int = 2) -> str:
        """`0.95 (IQR 0.93-0.97, 0.90-1.01)`: median, interquartile range, min-max."""
        f = f"{{:.{digits}f}}"
        return (
            f"{f.format(self.median)} (IQR {f.format(self.q1)}-{f.format(self.q3)}, "
            f"{f.format(self.min)}-{f.format(self.max)})"
        )

    def as_dict(self) -> dict:
        return {"median": self.median, "q1": self.q1, "q3": self.q3, "min": self.min, "max": self.max, "n": self.n}


@dataclass(frozen=True)
class LoadNote:
    """The 1-minute load average against the cores this process may run on."""

    load_1min: float | None
    cores: int

    @property
    def overloaded(self) -> bool:
        return self.load_1min is not None and self.load_1min > self.cores

    def text(self) -> str:
        if self.load_1min is None:
            return f"load average unknown ({self.cores} cores)"
        s = f"load average {self.load_1min:.2f} on {self.cores} cores"
        if self.overloaded:
            s += " — WARNING: load above the core count, timings are disturbed (paired ratios hold up best)"
        return s

    def as_dict(self) -> dict:
        return {"load_avg_1min": self.load_1min, "cores": self.cores, "overloaded": self.overloaded}


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def read_load() -> float | None:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return None


def load_note(cores: int | None = None, load: Callable[[], float | None] = read_load) -> LoadNote:
    """The load average now; `cores` defaults to the usable cores."""
    return LoadNote(load(), usable_cores() if cores is None else int(cores))


@dataclass(frozen=True)
class PairedResult:
    """Seconds per timed round of each variant, in run order, and the load around them."""

    times: dict[str, list[float]]
    warmup: int
    order: str
    load_before: LoadNote
    load_after: LoadNote
    cpu_times: dict[str, list[float]] | None = None  # the same runs on the CPU-time clock
    _stats: dict = field(default_factory=dict, compare=False, repr=False)

    def cpu(self) -> PairedResult:
        """The same rounds measured in CPU time (every method then reads those)."""
        if self.cpu_times is None:
            raise ValueError("this run recorded no CPU time (cpu_clock=None)")
        return PairedResult(self.cpu_times, self.warmup, self.order, self.load_before, self.load_after)

    @property
    def names(self) -> list[str]:
        return list(self.times)

    @property
    def pairs(self) -> int:
        return len(next(iter(self.times.values())))

    @property
    def load(self) -> LoadNote:
        """The higher of the loads read before and after the rounds."""
        a, b = self.load_before, self.load_after
        if a.load_1min is None:
            return b
        if b.load_1min is None:
            return a
        return a if a.load_1min >= b.load_1min else b

    def spread(self, name: str) -> Spread:
        if name not in self._stats:
            self._stats[name] = Spread.of(self.times[name])
        return self._stats[name]

    def median(self, name: str) -> float:
        return self.spread(name).median

    def min(self, name: str) -> float:
        return self.spread(name).min

    def ratios(self, a: str, b: str) -> list[float]:
        """A_i / B_i per round (rounds where B took no time are skipped)."""
        return [x / y for x, y in zip(self.times[a], self.times[b]) if y > 0]

    def ratio(self, a: str, b: str) -> Spread:
        """The per-round ratios A / B: median with quartiles and extremes."""
        r = self.ratios(a, b)
        if not r:
            raise ValueError(f"no round with a positive time for {b!r}")
        return Spread.of(r)

    def ratio_to(self, a: str, per_round: Callable[[int], float]) -> Spread:
        """A_i / f(i) for a per-round reference built from other variants' times in the
        same round (e.g. a sum of timed pieces: a floor)."""
        r = []
        for i, x in enumerate(self.times[a]):
            y = per_round(i)
            if y > 0:
                r.append(x / y)
        if not r:
            raise ValueError(f"no round with a positive reference for {a!r}")
        return Spread.of(r)

    def as_dict(self, scale: float = 1.0) -> dict:
        """Per variant: median, min, every time (times `scale`, e.g. 1e3 for ms)."""
        out = {
            "pairs": self.pairs,
            "warmup": self.warmup,
            "order": self.order,
            "load_before": self.load_before.as_dict(),
            "load_after": self.load_after.as_dict(),
            "variants": {
                n: {"median": self.median(n) * scale, "min": self.min(n) * scale, "times": [t * scale for t in v]}
                for n, v in self.times.items()
            },
        }
        if self.cpu_times is not None:
            cpu = self.cpu()
            for n, v in self.cpu_times.items():
                out["variants"][n].update(cpu_median=cpu.median(n) * scale, cpu_times=[t * scale for t in v])
        return out


def paired(
    variants: Mapping[str, Callable[[], object]],
    pairs: int = MIN_PAIRS,
    warmup: int = 3,
    *,
    order: str = "rotate",
    clock: Callable[[], float] = time.perf_counter,
    cpu_clock: Callable[[], float] | None = time.process_time,
    sync: Callable[[], object] | None = None,
    cores: int | None = None,
    load: Callable[[], float | None] = read_load,
) -> PairedResult:
    """Time every variant `pairs` times, interleaved: round i runs each variant once.

    `warmup` untimed rounds first (same interleaving).  `order`: "rotate" shifts the order
    by one each round (AB BA AB ... for two), "fixed" keeps it (AB AB ...).  `sync` (e.g.
    `torch.cuda.synchronize`) is called before reading the clocks on both sides of a run.
    `cpu_clock` (None: not read) is read beside `clock` for `PairedResult.cpu()`.
    """
    if not variants:
        raise UserError("paired timing: no variants")
    if pairs < 1:
        raise UserError(f"paired timing: pairs must be >= 1, got {pairs}")
    if warmup < 0:
        raise UserError(f"paired timing: warmup must be >= 0, got {warmup}")
    if order not in ("rotate", "fixed"):
        raise UserError(f"paired timing: order {order!r} unknown (use rotate, fixed)")
    names = list(variants)
    fns = [variants[n] for n in names]
    times: dict[str, list[float]] = {n: [] for n in names}
    cpu_times: dict[str, list[float]] | None = None if cpu_clock is None else {n: [] for n in names}

    def round_order(r: int) -> list[int]:
        shift = r % len(names) if order == "rotate" else 0
        return [(j + shift) % len(names) for j in range(len(names))]

    for r in range(warmup):
        for j in round_order(r):
            fns[j]()
    before = load_note(cores, load)
    for r in range(pairs):
        for j in round_order(r):
            if sync is not None:
                sync()
            c0 = cpu_clock() if cpu_clock is not None else 0.0
            t0 = clock()
            fns[j]()
            if sync is not None:
                sync()
            t1 = clock()
            times[names[j]].append(t1 - t0)
            if cpu_times is not None:
                cpu_times[names[j]].append(cpu_clock() - c0)
    after = load_note(cores, load)
    return PairedResult(times, warmup, order, before, after, cpu_times)
