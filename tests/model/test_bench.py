import json

from ops.bench import bench_model


def test_benchmark_script_reports_every_row(capsys):
    assert (
        bench_model.main(["--config", "tiny", "--repeats", "1", "--warmup", "0", "--joint-steps", "2", "--json"]) == 0
    )
    report = json.loads(capsys.readouterr().out)
    rows = {(r["variant"], r["stage"]) for r in report["training"]}
    assert ("brainwam", "fuse") in rows and ("tri-mot", "fuse") in rows and len(rows) == 12
    async_rows = [r for r in report["sampling"] if r["schedule"] == "async" and r["cache"]]
    assert [r["video_layers"] for r in async_rows] == [2 * (k + 1) for k in range(4)]
    assert all(r["ms"] > 0 for r in report["training"] + report["sampling"])
    # the sampling rows are bench_latency's: paired with their floor and their other-cache twin
    assert all(r["latency_over_floor"] > 0 and r["over_other_cache"] > 0 for r in report["sampling"])
    assert report["env"]["repeats"] == 1 and "load_overloaded" in report["env"]
