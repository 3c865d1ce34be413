"""The `brainwam` command line.

Exit codes: 0 ok; 1 a failure at run time; 2 bad input (spec, flags, data) with one
line saying what and where; 75 a run stopped on a signal (Ctrl-C's SIGINT, SIGTERM,
SIGUSR2), its stages saved, "stopped at step N (SIGINT); rerun to resume"; 130 a
command interrupted by Ctrl-C before a run started.  `--debug` shows tracebacks.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import signal
import sys
import tempfile
from pathlib import Path

from base.errors import RunError, SpecError, UserError
from pipeline import site

EXIT_STOPPED = 75  # a run stopped on a signal; a rerun resumes (EX_TEMPFAIL, as the stages use)
EXIT_INTERRUPTED = 130  # Ctrl-C before a run started: nothing ran (128 + SIGINT, as shells say)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        self.exit(2, f"error: {self.prog}: {message}\n")


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: given before or after the command, the flag is not reset by the other.
    p.add_argument(
        "--store",
        type=Path,
        default=argparse.SUPPRESS,
        help="artifact store folder (default: $BRAINWAM_STORE or ./brainwam-store)",
    )
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return p


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    parser = _Parser(prog="brainwam", description=__doc__.splitlines()[0], parents=[common])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    from pipeline.spec import builtin_specs

    builtin = ", ".join(builtin_specs())  # the site's (pipeline.site), not pipeline's

    def spec_args(p):
        p.add_argument("spec", help=f"a spec file, or a built-in spec name ({builtin})")
        p.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="STAGE.KEY=VALUE",
            help="override a param, resources.X or frozen",
        )
        p.add_argument("--force", action="append", default=[], metavar="STAGE")
        p.add_argument(
            "--downstream",
            action="append",
            default=[],
            metavar="STAGE",
            help="run STAGE and what depends on it; upstream taken as it is",
        )
        p.add_argument("--only", action="append", default=[], metavar="STAGE")
        p.add_argument("--json", action="store_true")

    p = sub.add_parser("run", parents=[common], help="run a pipeline")
    spec_args(p)
    p.add_argument(
        "--executor", default="local", choices=["local", "slurm"], help="local (default) or slurm (one job per stage)"
    )
    p.add_argument("--dry-run", action="store_true", help="plan only")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--no-wait", action="store_true", help="slurm: submit and return; follow with `brainwam status SPEC`"
    )
    p.add_argument(
        "--signal-lead",
        type=int,
        default=None,
        metavar="S",
        help="slurm: warn a job S seconds before its time limit to save (default: a tenth of the limit, 10..300 s)",
    )
    p.add_argument(
        "--max-timeouts",
        type=int,
        default=3,
        metavar="N",
        help="slurm: requeues after a time-limit save, per stage (default 3)",
    )
    p = sub.add_parser(
        "status",
        parents=[common],
        help="each stage's state and result for the latest run of SPEC (local, or its Slurm jobs)",
    )
    p.add_argument("spec")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("cancel", parents=[common], help="cancel the Slurm jobs of the latest submission of SPEC")
    p.add_argument("spec")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("plan", parents=[common], help="what would run and why")
    spec_args(p)
    p = sub.add_parser("artifacts", parents=[common], help="list artifacts")
    p.add_argument("--json", action="store_true")
    p.add_argument("--derived-from", metavar="REF", help="only artifacts derived from REF, at any depth")
    p = sub.add_parser("show", parents=[common], help="one artifact's manifest")
    p.add_argument("ref")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("lineage", parents=[common], help="an artifact's upstream graph")
    p.add_argument("ref")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--json", action="store_true")
    g.add_argument("--dot", action="store_true")
    g.add_argument(
        "--openlineage", type=Path, metavar="PATH", help="write OpenLineage run events (one JSON a line) to PATH"
    )
    p.add_argument(
        "--downstream", action="store_true", help="list what was derived from REF instead (any depth), with status"
    )
    p = sub.add_parser("diff", parents=[common], help="what differs between two artifacts' histories")
    p.add_argument("a", metavar="A")
    p.add_argument("b", metavar="B")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("verify", parents=[common], help="re-hash artifacts (exit 1 if corrupt)")
    p.add_argument("ref", nargs="?")
    p = sub.add_parser("gc", parents=[common], help="drop abandoned work and old checkpoints")
    p.add_argument("--keep", type=int, default=2, help="checkpoints kept per run")
    p.add_argument("--dry-run", action="store_true")
    for name, command in site.commands().items():
        command.add_arguments(sub.add_parser(name, parents=[common], help=command.help), common)
    return parser


# -- commands --------------------------------------------------------------------------------


def _store(args, create: bool = False):
    """The store of `--store`; only `run` creates one (a read-only command is refused
    one that does not exist)."""
    from artifacts.store import Store

    return Store(getattr(args, "store", None), create=create)


def _load(args):
    from pipeline.bind import bind
    from pipeline.spec import load_spec

    spec = load_spec(args.spec, args.overrides)
    # A matrix stage's name stands for all its expansions (and an unknown name is refused).
    args.force = spec.resolve_names(args.force, "--force {name}: ")
    return spec, bind(spec)


@contextlib.contextmanager
def _store_or_empty(args):
    """The store, or, where none exists yet, an empty one in a temporary folder: a plan
    against nothing says that everything runs, and creates no store."""
    from artifacts.store import Store, default_store_path

    root = Path(getattr(args, "store", None) or default_store_path())
    if (root / "artifacts").is_dir() or (root.exists() and not root.is_dir()):
        yield _store(args)
        return
    with tempfile.TemporaryDirectory(prefix="brainwam-plan-") as tmp:
        yield Store(Path(tmp) / "store")


def cmd_plan(args) -> int:
    from pipeline.plan import plan

    spec, bound = _load(args)
    with _store_or_empty(args) as store:
        decisions = plan(store, spec, bound, force=args.force, only=args.only, downstream=args.downstream)
    if args.json:
        stages = {
            k: {
                **d.to_json(),
                "program": bound[k].program.name,
                "params": bound[k].params,
                "resources": dataclasses.asdict(bound[k].spec.resources),
            }
            for k, d in decisions.items()
        }
        print(json.dumps({"spec": spec.source, "stages": stages}, indent=2))
        return 0
    for name in [n for n in spec.topo_order() if n in decisions]:
        d, b = decisions[name], bound[name]
        r = b.spec.resources
        print(f"{name:<16} {d.action:<7} {'; '.join(d.reasons)}")
        gpus = f", {r.gpus_per_node} GPUs/node" if r.gpus_per_node else ""
        print(
            f"{'':<16} {b.program.name}: {r.nodes} node(s) x {r.nproc_per_node} procs{gpus}, "
            f"limit {r.time_limit}; " + ", ".join(f"{k}={v}" for k, v in b.params.items())
        )
    return 0


def cmd_run(args) -> int:
    from pipeline.engine import Engine
    from pipeline.executors import make_executor
    from pipeline.report import Reporter

    if args.dry_run:
        return cmd_plan(args)
    if args.executor == "slurm":
        return cmd_run_slurm(args)
    spec, bound = _load(args)
    engine = Engine(
        _store(args, create=True),
        spec,
        bound,
        make_executor(args.executor),
        force=args.force,
        only=args.only,
        downstream=args.downstream,
        reporter=Reporter(quiet=args.quiet),
        argv=sys.argv[1:],
    )

    def on_signal(signum, _frame):
        engine.request_stop(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2):
        signal.signal(sig, on_signal)
    results = engine.run()
    if not args.quiet:
        _show_outputs(engine.store, engine.spec, engine.bound, results)
    engine.reporter.summary(engine.spec.topo_order(), results)
    if args.json:
        print(json.dumps({"stages": {k: r.to_json() for k, r in results.items()}}, indent=2))
    code = _exit_code(results)
    if code == 0 and (engine.stop.is_set() or any(r.status == "stopped" for r in results.values())):
        for name in engine.spec.topo_order():
            if name in results and results[name].status == "stopped":
                print(f"{name}: {results[name].reason}", file=sys.stderr)
        if not any(r.status == "stopped" for r in results.values()):
            left = [n for n in engine.spec.topo_order() if n in results and results[n].status == "skipped"]
            if not left:
                return 0  # the signal came after the last stage ended: nothing was stopped
            print(
                f"run stopped ({engine.stop_signal}) before {', '.join(left)} started; rerun to resume",
                file=sys.stderr,
            )
        return EXIT_STOPPED
    return code


def _show_outputs(store, spec, bound, results) -> None:
    """Print the files each program declares in `show` (report tables), to stderr so
    that `--json` output stays machine-readable."""
    for name in spec.topo_order():
        result = results.get(name)
        files = bound[name].program.show
        if not files or result is None or result.artifact is None:
            continue
        root = store.path_of(result.artifact)
        for rel in files:
            if (root / rel).is_file():
                print(f"\n== {name}: {rel} ==\n{(root / rel).read_text().rstrip()}", file=sys.stderr)


def _exit_code(results) -> int:
    failed = [r for r in results.values() if r.status == "failed"]
    if not failed:
        return 0
    return 2 if all(r.bad_input for r in failed) else 1


def cmd_run_slurm(args) -> int:
    from pipeline.bind import bind
    from pipeline.report import Reporter
    from pipeline.spec import apply_overrides, parse_spec, read_spec_text
    from pipeline.submission import SlurmOptions, submit, wait

    if args.max_timeouts < 0 or (args.signal_lead is not None and args.signal_lead < 1):
        raise UserError("--max-timeouts must be >= 0 and --signal-lead >= 1")
    source, text = read_spec_text(args.spec)
    spec = parse_spec(source, text)
    apply_overrides(spec, args.overrides)
    args.force = spec.resolve_names(args.force, "--force {name}: ")
    bound = bind(spec)
    store = _store(args, create=True)
    reporter = Reporter(quiet=args.quiet)
    options = SlurmOptions(wait=not args.no_wait, signal_lead=args.signal_lead, max_timeouts=args.max_timeouts)
    sub, known = submit(
        store,
        spec,
        bound,
        text,
        args.overrides,
        force=args.force,
        only=args.only,
        downstream=args.downstream,
        options=options,
        reporter=reporter,
        argv=sys.argv[1:],
    )
    if args.no_wait:
        if args.json:
            print(
                json.dumps(
                    {
                        "run_id": sub.run_id,
                        "stages": {
                            n: {
                                **(
                                    known[n].to_json()
                                    if n in known
                                    else {
                                        "status": "submitted",
                                        "artifact": None,
                                        "reason": r.get("reason", ""),
                                        "resumed_from_step": None,
                                    }
                                ),
                                "job_id": r.get("job_id"),
                            }
                            for n, r in sub.stages.items()
                        },
                    },
                    indent=2,
                )
            )
        return _exit_code(known)
    results = wait(store, sub, reporter)
    if not args.quiet:
        _show_outputs(store, spec, bound, results)
    if args.json:
        print(
            json.dumps(
                {
                    "run_id": sub.run_id,
                    "stages": {n: {**r.to_json(), "job_id": sub.stages[n].get("job_id")} for n, r in results.items()},
                },
                indent=2,
            )
        )
    return _exit_code(results)


def _spec_key(spec: str) -> str:
    from pipeline.spec import read_spec_text
    from pipeline.submission import spec_key

    return spec_key(read_spec_text(spec)[0])


def cmd_status(args) -> int:
    from pipeline.ledger import latest_run, local_status
    from pipeline.submission import Submission, status

    store, key = _store(args), _spec_key(args.spec)
    sub, local = Submission.latest(store, key), latest_run(store.runs_dir, key)
    if local is not None and (sub is None or local["_started"] >= sub.data.get("created", 0)):
        return _print_local_status(local_status(local), args.json)
    if sub is None:
        raise UserError(f"{key}: no Slurm submission of this spec, nor a local run of it, in store {store.root}")
    report = status(store, key)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"run {report['run_id']}{' (cancelled)' if report['cancelled'] else ''}")
    for name, s in report["stages"].items():
        state = s["state"] or "-"
        if s["slurm_reason"] and s["slurm_reason"] != "None":
            state += f" ({s['slurm_reason']})"
        requeues = f" requeued {s['requeues']}x" if s["requeues"] else ""
        print(f"{name:<16} job {s['job_id'] or '-':<8} {state:<24} {s['status']:<8} {s['reason']}{requeues}")
    return 0


def _print_local_status(report: dict, as_json: bool) -> int:
    """The latest local run of a spec, from its ledger: the run, then one row a stage."""
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"run {report['run_id']} (local, pid {report['pid']} on {report['host']}): {report['state']}")
    for name, s in report["stages"].items():
        print(f"{name:<16} {s['state']:<8} {s['status']:<8} {s['artifact'] or '-':<22} {s['reason']}".rstrip())
    return 0


def cmd_cancel(args) -> int:
    from pipeline.submission import cancel

    cancelled = cancel(_store(args), _spec_key(args.spec))
    if args.json:
        print(json.dumps({"cancelled": cancelled}, indent=2))
    elif cancelled:
        for name, job in sorted(cancelled.items()):
            print(f"cancelled {name} (job {job})")
    else:
        print("no jobs in flight")
    return 0


def _summary_row(m: dict) -> str:
    size = sum(f["size"] for f in m["files"].values())
    extra = f" step {m['step']}" if "step" in m else ""
    return (
        f"{m['id']}  {m['stage'] + ':v' + str(m['version']):<22} {m['kind']:<13} "
        f"{size / 1e6:9.2f} MB  {m['digest'][:12]}{extra}"
    )


def cmd_artifacts(args) -> int:
    store = _store(args)
    manifests = store.all()
    if args.derived_from:
        from artifacts.lineage import derived_ids

        derived = derived_ids(manifests, store.get(args.derived_from)["id"])
        manifests = [m for m in manifests if m["id"] in derived]
    if args.json:
        print(
            json.dumps(
                [
                    {k: m[k] for k in ("id", "stage", "version", "kind", "digest", "fingerprint", "created")}
                    for m in manifests
                ],
                indent=2,
            )
        )
    else:
        for m in manifests:
            print(_summary_row(m))
    return 0


def cmd_show(args) -> int:
    m = _store(args).get(args.ref)
    if args.json:
        print(json.dumps(m, indent=2, sort_keys=True))
        return 0
    print(_summary_row(m))
    for key in ("program", "fingerprint", "params", "seed", "code", "environment", "metrics", "resumed_from"):
        if m.get(key) is not None:
            value = m[key]
            if key == "code":
                value = {k: v for k, v in value.items() if k != "files"}
            print(f"  {key}: {json.dumps(value, sort_keys=True)}")
    for inp in m.get("inputs", []):
        print(f"  input {inp['name']}: {inp['stage']}:v{inp['version']} {inp['id']} {inp['digest'][:12]}")
    print(f"  files: {len(m['files'])}")
    _print_show_files(_store(args).path_of(m["id"]), m.get("program"))
    return 0


def _print_show_files(root: Path, program: str | None) -> None:
    """The payload files the artifact's program declares in `show` (its tables)."""
    from pipeline.program import load_program

    if not program:
        return
    try:
        files = load_program(program, f"artifact program {program!r}").program.show
    except SpecError:
        return  # a program no longer registered: the manifest above is all there is
    for rel in files:
        if (root / rel).is_file():
            print(f"\n== {rel} ==\n{(root / rel).read_text().rstrip()}")


def cmd_lineage(args) -> int:
    from artifacts.lineage import lineage, to_dot

    if args.openlineage is not None:
        from pipeline.openlineage import export

        if args.downstream:
            raise UserError("lineage: --openlineage exports the upstream graph and does not combine with --downstream")
        events, artifacts = export(_store(args), args.ref, args.openlineage)
        print(f"wrote {events} OpenLineage events ({artifacts} artifacts) to {args.openlineage}")
        return 0
    if args.downstream:
        if args.dot:
            raise UserError("lineage: --dot draws the upstream graph and does not combine with --downstream")
        return _print_downstream(args)
    graph = lineage(_store(args), args.ref)
    if args.json:
        print(json.dumps(graph, indent=2, sort_keys=True))
    elif args.dot:
        print(to_dot(graph), end="")
    else:
        for node in graph["artifacts"].values():
            ups = [e for e in graph["edges"] if e["to"] == node["id"]]
            src = ", ".join(f"{e['input']}={graph['artifacts'][e['from']]['ref']}" for e in ups)
            print(f"{node['ref']:<22} {node['kind']:<13} {node['digest'][:12]}  {src}")
    return 0


def _print_downstream(args) -> int:
    from artifacts.lineage import downstream

    graph = downstream(_store(args), args.ref)
    if args.json:
        print(json.dumps(graph, indent=2))  # artifacts stay in (depth, stage, version) order
        return 0
    nodes = graph["artifacts"]
    print(f"derived from {graph['ref']} ({graph['root']}): {len(nodes)} artifact(s)")
    if nodes:
        print(f"{'REF':<22} {'KIND':<13} {'DIGEST':<12}  {'STATUS':<10} {'DEPTH':>5}  INPUTS")
    for node in nodes.values():
        ups = [e for e in graph["edges"] if e["to"] == node["id"]]
        src = ", ".join(f"{e['input']}={nodes[e['from']]['ref'] if e['from'] in nodes else graph['ref']}" for e in ups)
        print(
            f"{node['ref']:<22} {node['kind']:<13} {node['digest'][:12]}  {node['status']:<10} {node['depth']:>5}  {src}"
        )
    return 0


def _diff_value(value) -> str:
    if isinstance(value, str):
        return value[:12] if len(value) == 64 and all(c in "0123456789abcdef" for c in value) else value
    return "-" if value is None else json.dumps(value, sort_keys=True)


def cmd_diff(args) -> int:
    """Exit 0 whether or not the two differ (`same` in --json says which); 2 for a bad ref."""
    from artifacts.diff import diff, rows

    result = diff(_store(args), args.a, args.b)
    flat = rows(result)
    if args.json:
        print(json.dumps({**result, "rows": flat}, indent=2))
        return 0
    for side in ("a", "b"):
        s = result[side]
        print(f"{side}: {s['ref']:<22} {s['id']}  {s['kind']:<13} digest {s['digest'][:12]}")
    if result["same"]:
        print("no differences")
        return 0
    table = [("WHERE", "SECTION", "KEY", "OLD", "NEW")]
    for r in flat:
        table.append(("/".join(r["path"]) or ".", r["section"], r["key"], _diff_value(r["old"]), _diff_value(r["new"])))
    widths = [max(len(row[i]) for row in table) for i in range(4)]
    for row in table:
        print("  ".join(cell.ljust(w) for cell, w in zip(row[:4], widths)) + "  " + row[4])
    return 0


def cmd_verify(args) -> int:
    store = _store(args)
    manifests = [store.get(args.ref)] if args.ref else store.all()
    bad = 0
    for m in manifests:
        problems = store.check(m, full=True)
        for problem in problems:
            print(f"corrupt: {m['stage']}:v{m['version']} {problem}")
        bad += bool(problems)
    if not args.ref:
        for problem in store.unreadable:
            print(f"corrupt: {problem}")
            bad += 1
    print(f"verified {len(manifests)} artifacts: {len(manifests)} checked, {bad} corrupt")
    return 1 if bad else 0


def cmd_gc(args) -> int:
    from artifacts.gc import collect

    for item in collect(_store(args), keep=args.keep, dry_run=args.dry_run):
        print(("would remove " if args.dry_run else "removed ") + item)
    return 0


COMMANDS = {
    "run": cmd_run,
    "plan": cmd_plan,
    "artifacts": cmd_artifacts,
    "show": cmd_show,
    "lineage": cmd_lineage,
    "diff": cmd_diff,
    "verify": cmd_verify,
    "gc": cmd_gc,
    "status": cmd_status,
    "cancel": cmd_cancel,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        builtin = COMMANDS.get(args.command)
        return builtin(args) if builtin else site.commands()[args.command].run(args)
    except (UserError, RunError) as exc:
        if getattr(args, "debug", False):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `brainwam ... | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
