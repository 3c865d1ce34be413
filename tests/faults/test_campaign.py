"""The seeded fault campaign at CI size: one uninterrupted reference run of the campaign's
five-stage spec, then nine faults (every kind once, over the stages), each rerun to
completion: the same final ids as the reference, `verify` clean, no process left over,
every damaged file named.  `python -m tests.faults.campaign SEED N` runs the big one."""

from __future__ import annotations

import pytest

from tests.faults.campaign import DAMAGE, KINDS, STAGES, draw_plan, format_row, run_campaign

SEED, N = 3, 9


def test_the_plan_is_seeded_and_each_round_of_nine_covers_every_kind():
    plan = draw_plan(SEED, 50)
    assert plan == draw_plan(SEED, 50) and plan != draw_plan(SEED + 1, 50)
    for start in range(0, 45, 9):
        assert sorted(f.kind for f in plan[start : start + 9]) == sorted(KINDS)
    for f in plan:
        assert f.stage in STAGES
        if f.stage == "train":  # the training stage's point is a hold
            assert f.step is not None and f.delay is None
        elif f.kind in DAMAGE:
            assert f.at_rest and f.point == "at rest"
        else:
            assert 0 <= f.delay <= 2.0


@pytest.mark.process
def test_a_ci_sized_campaign_loses_nothing_and_leaves_nothing(tmp_path):
    lines: list[str] = []
    rows = run_campaign(SEED, N, tmp_path, out=lines.append)
    report = "\n".join(lines)
    assert len(rows) == N and {r.fault.kind for r in rows} == set(KINDS), report
    assert len({r.fault.stage for r in rows}) >= 4, report
    for row in rows:
        assert not row.skipped or row.fault.kind == "enospc", report  # only a mount may be refused
        assert row.ok, f"{format_row(row)}: {row.problems}\n{report}"
        if row.skipped:
            continue
        assert row.rerun_rc == 0 and row.ids_equal and row.verify_clean and row.survivors == 0, report
        assert row.damage_named is (True if row.fault.kind in DAMAGE else None), report
