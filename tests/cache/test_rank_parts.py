"""The rank-split build skeleton both caches use (artifacts/rank_parts.py): a rank's part
is written only when its share succeeded, every rank stops when any rank failed, and
every rank reads every part in rank order."""

from __future__ import annotations

import json

import pytest

from artifacts.rank_parts import build_by_rank, part_path
from base.errors import UserError
from base.ranks import Ranks


class OtherRankFailed(Ranks):
    def any_failed(self, failed: bool) -> bool:
        return True


def run(tmp_path, share, *, fail_on=None, rank=0, world_size=1, ranks=None):
    done, seen = [], []

    def work(item):
        if item == fail_on:
            raise UserError(f"bad item {item}")
        done.append(item)

    parts = build_by_rank(
        share,
        work,
        lambda: {"rank": rank, "done": list(done)},
        tmp_path,
        rank=rank,
        world_size=world_size,
        ranks=ranks or Ranks(),
        who="build",
        progress=lambda k, n: seen.append((k, n)),
    )
    return parts, seen


def test_one_rank_writes_its_part_and_reads_it_back(tmp_path):
    parts, seen = run(tmp_path, ["a", "b"])
    assert parts == [{"rank": 0, "done": ["a", "b"]}]
    assert seen == [(0, 2), (1, 2), (2, 2)]
    assert json.loads(part_path(tmp_path, 0, 1).read_text()) == parts[0]


def test_a_failed_share_writes_no_part_and_raises_its_own_error(tmp_path):
    with pytest.raises(UserError, match="bad item b"):
        run(tmp_path, ["a", "b", "c"], fail_on="b")
    assert not part_path(tmp_path, 0, 1).exists()


def test_a_failure_on_another_rank_stops_this_one_too(tmp_path):
    with pytest.raises(UserError, match="build: another rank failed"):
        run(tmp_path, ["a"], rank=1, world_size=2, ranks=OtherRankFailed(2))
    assert json.loads(part_path(tmp_path, 1, 2).read_text()) == {"rank": 1, "done": ["a"]}


def test_every_part_comes_back_in_rank_order(tmp_path):
    part_path(tmp_path, 0, 2).write_text(json.dumps({"rank": 0, "done": ["x"]}))
    parts, _ = run(tmp_path, ["y"], rank=1, world_size=2)
    assert parts == [{"rank": 0, "done": ["x"]}, {"rank": 1, "done": ["y"]}]
