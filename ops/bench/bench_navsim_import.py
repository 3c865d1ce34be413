"""Benchmark: NAVSIM conversion throughput (frames/s per core, 8 cameras each), where the
time goes, and how far it is from the floor.

    python -m ops.bench.bench_navsim_import [--logs 4] [--frames 60] [--repeats 7]

Writes a fixture in the exact NAVSIM format (tests/navsim/fixture.py: nuPlan GPKG map,
log pickles, one JPEG per camera per frame), then converts it on one process, as one
rank of `import_navsim` does.  The floor is the work no converter can skip, on the same
JPEG bytes: read each blob, write it into one file per log and fsync.  The mcap floor is
what no converter that writes its logs with the mcap library can skip: read each blob,
then write the conversion's own records (read back beforehand, untimed) again through
mcap's writer with the same chunking, one file per log, and fsync.  The store's
commit then digests every file once (sha256); that is printed on its own line.  Floor and conversion alternate (ABAB...) so drifting
load hits both alike; the table gives medians over the pairs and the median of the
per-pair ratios.  The location's map is read once per process (a real split has hundreds
of logs per location), so the steady-state rate leaves that one read out; it is shown
on its own.  Prints the machine and its load; figures depend on both.
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path


def _floor(logs: list[list[Path]], dst: Path) -> float:
    """Seconds to read, write and fsync every blob, one output file per log."""
    t = time.perf_counter()
    for i, blobs in enumerate(logs):
        with open(dst / f"floor-{i}.bin", "wb") as out:
            for p in blobs:
                out.write(p.read_bytes())
            out.flush()
            os.fsync(out.fileno())
    return time.perf_counter() - t


def _blobs_by_log(sensor_root: Path) -> dict[str, list[Path]]:
    return {d.name: sorted(d.rglob("*.jpg")) for d in sorted(p for p in sensor_root.iterdir() if p.is_dir())}


def _records(log: Path) -> dict:
    """A converted log's metadata, schemas, channels and messages in file order, read
    untimed, with the file's bytes to check a rewrite against."""
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        return {
            "metadata": [(m.name, m.metadata) for m in reader.iter_metadata()],
            "schemas": sorted(summary.schemas.values(), key=lambda x: x.id),
            "channels": sorted(summary.channels.values(), key=lambda x: x.id),
            "messages": [
                (m.channel_id, m.log_time, m.publish_time, m.data)
                for _, _, m in reader.iter_messages(log_time_order=False)
            ],
            "bytes": log.read_bytes(),
        }


def _rewrite(records: dict, out) -> None:
    """The records again through the mcap library's writer, as the converter calls it."""
    from mcap.writer import CompressionType, Writer

    from drive.logs.writer import LIBRARY
    from drive.navsim.convert import CHUNK_BYTES

    w = Writer(out, chunk_size=CHUNK_BYTES, compression=CompressionType.NONE)
    w.start(profile="", library=LIBRARY)
    for name, values in records["metadata"]:
        w.add_metadata(name, values)
    schemas = {x.id: x for x in records["schemas"]}
    channels = {x.id: x for x in records["channels"]}
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    for cid, log_time, publish_time, data in records["messages"]:
        if cid not in channel_ids:  # registered on first use, as LogWriter does
            ch = channels[cid]
            if ch.schema_id not in schema_ids:
                x = schemas[ch.schema_id]
                schema_ids[ch.schema_id] = w.register_schema(x.name, x.encoding, x.data)
            channel_ids[cid] = w.register_channel(ch.topic, ch.message_encoding, schema_ids[ch.schema_id])
        w.add_message(channel_ids[cid], log_time=log_time, data=data, publish_time=publish_time)
    w.finish()


def _mcap_floor(logs: list[tuple[list[Path], dict]], dst: Path) -> float:
    """Seconds to read every blob and write the conversion's own records again through
    the mcap library's writer, fsync'd, one file per log: what no converter that writes
    its MCAP with that library can skip."""
    t = time.perf_counter()
    for i, (blobs, records) in enumerate(logs):
        for p in blobs:
            p.read_bytes()
        with open(dst / f"mcap-{i}.mcap", "wb") as out:
            _rewrite(records, out)
            out.flush()
            os.fsync(out.fileno())
    return time.perf_counter() - t


def main() -> None:
    from artifacts.hashing import sha256_file
    from drive.navsim.convert import TIMES
    from drive.navsim.heap import GLIBC_DEFAULT, RAISED, set_mmap_threshold
    from drive.navsim.importer import Importer, Layout, plan_import
    from tests.navsim.fixture import write_navsim_dataset

    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-navsim-"))
    try:
        t = time.perf_counter()
        ds = write_navsim_dataset(
            tmp / "data",
            n_logs=args.logs,
            frames_per_log=args.frames,
            image_size=(args.width, args.height),
            with_lidar=False,
        )
        print(
            f"fixture: {args.logs} logs x {args.frames} frames x 8 cameras at {args.width}x{args.height} "
            f"written in {time.perf_counter() - t:.1f} s"
        )
        by_log = _blobs_by_log(ds.sensor_root)
        blobs = list(by_log.values())
        jpeg_bytes = sum(p.stat().st_size for log in blobs for p in log)
        layout = Layout(ds.root, ds.split, ds.maps_root)
        plan = plan_import(layout)

        def convert(r: int, variant: str) -> dict:
            out = tmp / f"out-{r}-{variant}"
            importer = Importer(layout, out, 120.0)
            phases = dict.fromkeys(TIMES, 0.0)
            frames = 0
            t = time.perf_counter()
            for path in plan.pickles:
                _, stats = importer.convert(path, None)
                frames += stats["frames"]
                for k in TIMES:
                    phases[k] += stats[k]
            wall = time.perf_counter() - t
            t = time.perf_counter()
            for f in sorted(out.glob("*.mcap")):  # what the store's commit re-reads
                sha256_file(f)
            commit_s = time.perf_counter() - t
            shutil.rmtree(out)
            return {
                "wall": wall,
                "steady": wall - importer.map_read_s,
                "frames": frames,
                "map_read": importer.map_read_s,
                "commit": commit_s,
                **phases,
            }

        # the records a conversion writes, read back once for the mcap writer's floor
        sample = tmp / "records"
        importer = Importer(layout, sample, 120.0)
        for path in plan.pickles:
            importer.convert(path, None)
        written = [(by_log[f.stem], _records(f)) for f in sorted(sample.glob("*.mcap"))]
        if len(written) != len(by_log):
            raise SystemExit(f"error: {len(written)} converted logs for {len(by_log)} sensor folders")
        for _, records in written:  # the floor writes what the conversion wrote, byte for byte
            buf = io.BytesIO()
            _rewrite(records, buf)
            if buf.getvalue() != records["bytes"]:
                raise SystemExit("error: the mcap floor's rewrite differs from the converted log")
            del records["bytes"]
        shutil.rmtree(sample)

        loads, rows = [], []
        tuned = True
        for r in range(args.repeats + 1):  # the first round warms caches and is not counted
            floor_dir = tmp / f"floor-{r}"
            floor_dir.mkdir()
            row = {"floor": _floor(blobs, floor_dir)}
            set_mmap_threshold(RAISED)  # the writer's chunk buffers, as import_navsim runs it
            row["mcap_floor"] = _mcap_floor(written, floor_dir)
            shutil.rmtree(floor_dir)
            # the allocator variants alternate too: glibc's default threshold, then what
            # import_navsim sets (drive/navsim/heap.py)
            for variant, threshold in (("default", GLIBC_DEFAULT), ("raised", RAISED)):
                tuned = set_mmap_threshold(threshold) and tuned
                row[variant] = convert(r, variant)
            loads.append(os.getloadavg()[0])
            if r:
                rows.append(row)
        pairs = [{**row["raised"], "floor": row["floor"], "mcap_floor": row["mcap_floor"]} for row in rows]

        def med(key: str, of=pairs) -> float:
            return statistics.median(p[key] for p in of)

        frames = pairs[0]["frames"]
        cores = os.cpu_count() or 1
        load = max(loads)
        print(
            f"machine: {cores} cores, {platform.processor() or platform.machine()}, "
            f"{platform.python_implementation()} {platform.python_version()}; load average up to {load:.2f}"
            + ("  WARNING: load above the core count, figures are pessimistic" if load > cores else "")
        )
        print(
            f"{len(rows)} interleaved rounds (floor, mcap floor, conversion with glibc's default mmap threshold, conversion "
            f"as import_navsim runs it) after one warm-up; {frames} frames, {jpeg_bytes / 1e6:.1f} MB of JPEG "
            f"per conversion; medians" + ("" if tuned else "; NOTE: not glibc, both variants are the same")
        )
        print(f"{'phase (as import_navsim runs)':<34} {'ms/frame':>9} {'share':>6}")
        names = {
            "parse_s": "pickle load + checks",
            "map_s": "map crop + route (per log)",
            "convert_s": "frames -> message fields",
            "read_s": "blob reads   (floor)",
            "serialise_s": "protobuf / JSON / MCAP records",
            "io_s": "write + fsync (floor)",
        }
        wall = med("wall")
        for k in TIMES:
            print(f"{names[k]:<34} {med(k) / frames * 1e3:>9.2f} {med(k) / wall:>6.1%}")
        other = statistics.median(p["steady"] - sum(p[k] for k in TIMES) for p in pairs)
        print(f"{'other (loop, stats)':<34} {other / frames * 1e3:>9.2f} {other / wall:>6.1%}")
        print(
            f"{'map read (once per location)':<34} {med('map_read') / frames * 1e3:>9.2f} "
            f"{med('map_read') / wall:>6.1%}   {med('map_read'):.2f} s per location"
        )

        def spread(values: list[float]) -> str:
            values = sorted(values)
            return f"median {statistics.median(values):.2f} (range {values[0]:.2f}-{values[-1]:.2f})"

        print(f"floor (read + write + fsync, timed alone): {frames / med('floor'):.1f} frames/s")
        for variant, label in (("default", "glibc default mmap threshold"), ("raised", "as import_navsim runs")):
            steady = [row[variant]["steady"] for row in rows]
            print(
                f"conversion, steady state, {label:<28}: {frames / statistics.median(steady):6.1f} frames/s "
                f"per core; x floor {spread([s / row['floor'] for s, row in zip(steady, rows)])}"
            )
        print(
            f"mcap floor (the blob reads and the conversion's own records through the mcap writer, fsync'd, "
            f"timed alone): {frames / med('mcap_floor'):.1f} frames/s; x floor "
            f"{spread([row['mcap_floor'] / row['floor'] for row in rows])}; conversion as import_navsim runs "
            f"x mcap floor {spread([row['raised']['steady'] / row['mcap_floor'] for row in rows])}"
        )
        print(
            f"per-round ratio default / raised (steady): "
            f"{spread([row['default']['steady'] / row['raised']['steady'] for row in rows])}"
        )
        print(f"conversion including the one map read (as import_navsim runs): {frames / wall:.1f} frames/s per core")
        print(
            f"then the store's commit digests each log once (sha256, in the engine): "
            f"{med('commit') / frames * 1e3:.2f} ms/frame, {frames / med('commit'):.0f} frames/s"
        )
        print("goal: >= 100 frames/s per core, steady state")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
