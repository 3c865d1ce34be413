"""ops/bench/bench_training.py runs end to end at the smallest sizes and reports every
ratio paired, with its goal (no timed assertion: the figures themselves are not checked)."""

from __future__ import annotations

import json

import torch

from ops.bench import bench_training


def test_bench_reports_paired_ratios_flops_and_goals(cache_dir, capsys):
    threads = torch.get_num_threads()
    args = ["--configs", "tiny", "--batch", "4", "--pairs", "2", "--warmup", "0", "--cache", str(cache_dir)]
    args += ["--overhead-steps", "1,2", "--stage-steps", "1"]
    try:
        assert bench_training.main([*args, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert bench_training.main(args) == 0
        text = capsys.readouterr().out
    finally:
        torch.set_num_threads(threads)

    [s] = out["stage3"]
    assert s["pairs"] == 2 and {len(v) for v in s["times_ms"].values()} == {2}
    assert set(s["variants"]) == {"frozen", "full", "peak/matmul"}
    frozen, full = s["variants"]["frozen"], s["variants"]["full"]
    assert 0 < frozen["trainable"] < full["trainable"]
    # full fine-tuning computes the weight gradients the frozen step skips
    assert 0 < frozen["flops"] < full["flops"]
    assert s["variants"]["peak/matmul"]["flops"] == 2 * 1024**3
    for clock in ("wall", "cpu"):
        assert s["frozen_over_full"][clock]["n"] == 2
        assert frozen["peak_fraction"][clock]["n"] == 2
    assert s["goals"] == {"frozen_over_full_max": 0.5, "peak_fraction_min": None}  # the peak goal is small's

    o = out["overhead"]
    assert o["steps"] == [1, 2] and o["goal_per_step_max"] == 1.05
    assert set(o["wall"]["medians_s"]) == {"trainer/1", "trainer/2", "bare/1", "bare/2"}
    assert o["cpu"]["whole_run_ratio"]["n"] == 2
    assert set(out["stages"]) == {"train_wam", "train_vla", "train_coord"}

    assert "frozen / full, paired (wall clock):" in text and "goal <= 0.50" in text
    assert "trainer / bare, per step, paired (CPU time):" in text and "goal <= 1.05" in text
    assert "load average" in text
