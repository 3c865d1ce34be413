"""base/timing.py: paired, interleaved timing, checked with a fake clock (no timed assertions)."""

from __future__ import annotations

import pytest

from base.errors import UserError
from base.timing import MIN_PAIRS, LoadNote, Spread, load_note, paired, quantile


class FakeClock:
    """A clock that only moves when a variant 'runs': each call adds that run's duration."""

    def __init__(self) -> None:
        self.now = 0.0
        self.calls: list[str] = []

    def __call__(self) -> float:
        return self.now

    def variant(self, name: str, durations: list[float]):
        it = iter(durations)

        def run() -> None:
            self.calls.append(name)
            self.now += next(it)

        return run


def test_rounds_interleave_and_rotate_after_the_warmup():
    clock = FakeClock()
    res = paired(
        {"a": clock.variant("a", [1.0] * 6), "b": clock.variant("b", [1.0] * 6)},
        pairs=4,
        warmup=2,
        clock=clock,
        load=lambda: 0.5,
        cores=2,
    )
    # two warm-up rounds, then four timed rounds, each running a and b once, order rotating
    assert clock.calls == ["a", "b", "b", "a"] + ["a", "b", "b", "a", "a", "b", "b", "a"]
    assert res.pairs == 4 and res.warmup == 2 and res.names == ["a", "b"]


def test_fixed_order_is_abab():
    clock = FakeClock()
    paired(
        {"a": clock.variant("a", [1.0] * 3), "b": clock.variant("b", [1.0] * 3), "c": clock.variant("c", [1.0] * 3)},
        pairs=3,
        warmup=0,
        order="fixed",
        clock=clock,
        load=lambda: None,
    )
    assert clock.calls == ["a", "b", "c"] * 3


def test_three_variants_rotate_through_every_position():
    clock = FakeClock()
    paired({n: clock.variant(n, [1.0] * 3) for n in "abc"}, pairs=3, warmup=0, clock=clock, load=lambda: None)
    assert clock.calls == ["a", "b", "c", "b", "c", "a", "c", "a", "b"]


def test_medians_minima_and_per_round_ratios():
    a = [2.0, 4.0, 3.0, 10.0, 3.0]
    b = [4.0, 4.0, 6.0, 5.0, 2.0]
    clock = FakeClock()
    res = paired(
        {"a": clock.variant("a", a), "b": clock.variant("b", b)},
        pairs=5,
        warmup=0,
        clock=clock,
        load=lambda: 1.0,
        cores=2,
    )
    assert res.times["a"] == a and res.times["b"] == b  # times stay in run order per variant
    assert (res.median("a"), res.min("a"), res.median("b"), res.min("b")) == (3.0, 2.0, 4.0, 2.0)
    r = res.ratio("a", "b")
    # per-round ratios 0.5, 1.0, 0.5, 2.0, 1.5 -> median 1.0, quartiles 0.5 / 1.5
    assert res.ratios("a", "b") == [0.5, 1.0, 0.5, 2.0, 1.5]
    assert (r.median, r.q1, r.q3, r.min, r.max, r.n) == (1.0, 0.5, 1.5, 0.5, 2.0, 5)
    # the ratio of medians (0.75) is not the median of ratios: the pairing is what counts
    assert res.median("a") / res.median("b") != r.median
    d = res.as_dict(scale=1e3)
    assert d["variants"]["a"]["median"] == 3000.0 and d["variants"]["b"]["times"] == [t * 1e3 for t in b]
    assert d["pairs"] == 5 and d["load_before"] == {"load_avg_1min": 1.0, "cores": 2, "overloaded": False}


def test_ratio_to_a_per_round_reference_sums_pieces_of_the_same_round():
    clock = FakeClock()
    res = paired(
        {
            "plan": clock.variant("plan", [5.0, 6.0, 9.0]),
            "x": clock.variant("x", [1.0, 2.0, 4.0]),
            "y": clock.variant("y", [1.0, 1.0, 1.0]),
        },
        pairs=3,
        warmup=0,
        clock=clock,
        load=lambda: None,
    )
    floor = res.ratio_to("plan", lambda i: 2 * res.times["x"][i] + res.times["y"][i])
    # per-round floors 3, 5, 9 -> ratios 5/3, 6/5, 1
    assert floor.median == pytest.approx(6.0 / 5.0) and floor.min == pytest.approx(1.0)


def test_sync_is_called_on_both_sides_of_every_timed_run():
    clock = FakeClock()
    synced = []
    paired(
        {"a": clock.variant("a", [1.0] * 5)},
        pairs=3,
        warmup=2,
        clock=clock,
        sync=lambda: synced.append(1),
        load=lambda: None,
    )
    assert len(synced) == 6


def test_load_note_warns_above_the_core_count():
    hot = load_note(2, load=lambda: 3.5)
    assert hot.overloaded and "WARNING" in hot.text() and "3.50 on 2 cores" in hot.text()
    calm = load_note(2, load=lambda: 1.9)
    assert not calm.overloaded and "WARNING" not in calm.text()
    assert not LoadNote(None, 2).overloaded and "unknown" in LoadNote(None, 2).text()
    assert load_note().cores >= 1


def test_the_higher_of_the_loads_around_the_rounds_is_reported():
    loads = iter([1.0, 4.0])
    clock = FakeClock()
    res = paired({"a": clock.variant("a", [1.0])}, pairs=1, warmup=0, clock=clock, load=lambda: next(loads), cores=2)
    assert res.load_before.load_1min == 1.0 and res.load.load_1min == 4.0 and res.load.overloaded


def test_quantiles_and_spread_text():
    assert quantile([4.0, 1.0, 3.0, 2.0], 0.5) == 2.5
    assert quantile([1.0, 2.0, 3.0, 4.0, 5.0], 0.9) == pytest.approx(4.6)
    assert quantile([7.0], 0.25) == 7.0
    s = Spread.of([1.0, 2.0, 3.0, 4.0, 5.0])
    assert s.text() == "3.00 (IQR 2.00-4.00, 1.00-5.00)"
    with pytest.raises(ValueError):
        quantile([], 0.5)


def test_bad_arguments_are_user_errors():
    for kw, msg in (
        ({"pairs": 0}, "pairs must be >= 1"),
        ({"warmup": -1}, "warmup must be >= 0"),
        ({"order": "random"}, "order 'random' unknown"),
    ):
        with pytest.raises(UserError, match=msg):
            paired({"a": lambda: None}, **kw)
    with pytest.raises(UserError, match="no variants"):
        paired({})
    assert MIN_PAIRS == 30


def test_cpu_time_is_read_beside_the_wall_clock():
    """A run that waits for a core takes longer on the wall clock, not in CPU time: the
    CPU-time ratio holds while the wall-clock one moves with the load."""
    wall, cpu = [0.0], [0.0]

    def variant(work: float, waits: list[float]):
        it = iter(waits)

        def run() -> None:
            cpu[0] += work
            wall[0] += work + next(it)

        return run

    res = paired(
        {"a": variant(1.0, [0.0, 3.0, 0.0]), "b": variant(2.0, [0.0, 0.0, 6.0])},
        pairs=3,
        warmup=0,
        clock=lambda: wall[0],
        cpu_clock=lambda: cpu[0],
        load=lambda: None,
    )
    assert res.times["a"] == [1.0, 4.0, 1.0] and res.cpu_times["a"] == [1.0, 1.0, 1.0]
    assert res.ratios("a", "b") == [0.5, 2.0, 0.125]
    c = res.cpu()
    assert c.ratio("a", "b").median == 0.5 and (c.ratio("a", "b").min, c.ratio("a", "b").max) == (0.5, 0.5)
    d = res.as_dict()
    assert d["variants"]["b"]["cpu_times"] == [2.0, 2.0, 2.0] and d["variants"]["b"]["cpu_median"] == 2.0
    none = paired(
        {"a": variant(1.0, [0.0])}, pairs=1, warmup=0, clock=lambda: wall[0], cpu_clock=None, load=lambda: None
    )
    assert none.cpu_times is None and "cpu_times" not in none.as_dict()["variants"]["a"]
    with pytest.raises(ValueError, match="no CPU time"):
        none.cpu()
