"""ops/bench/bench_optimizer.py runs end to end on the tiny config and prints one row per
config (no timed assertion: the figures themselves are not checked)."""

from __future__ import annotations

import torch

from ops.bench import bench_optimizer


def test_bench_row_names_the_config_its_tensors_and_the_paired_ratio():
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        row = bench_optimizer.bench("tiny", "vla-only", pairs=2)
    finally:
        torch.set_num_threads(threads)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "tiny" and len(cells) == 8
    import model

    net = model.build(model.with_variant(model.get_config("tiny"), "vla-only"), seed=0)
    trainable = [q for q in net.parameters() if q.requires_grad]
    assert int(cells[1]) == len(trainable) and int(cells[2].replace(",", "")) == sum(q.numel() for q in trainable)
    assert all(float(c) > 0 for c in (cells[3], cells[4], cells[5], cells[7]))
    assert "IQR" in cells[6]
