"""The layers of docs/architecture.md, checked on the source: every import (module level or
inside a function) points down an allowed arrow, and no two modules import each other,
however indirectly.  tests/ is part of the graph: its modules may import every package,
and the one arrow into it (OPS_TEST_FIXTURES) is declared, so no edge is left out."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("base", "artifacts", "pipeline", "model", "training", "drive", "tasks", "stages", "ops")
# Every package whose modules are nodes of the graph: the project's, and its tests.
SCANNED = (*PACKAGES, "tests")

# Each unit and the units it may import (besides itself).  Ground floor first.
ALLOWED: dict[str, set[str]] = {
    "base": set(),
    "artifacts": {"base"},
    "pipeline": {"base", "artifacts"},
    "model": {"base", "artifacts"},  # knows nothing of the pipeline
    # The training loop and its parts: nothing of the pipeline, the model or driving data.
    "training": {"base", "artifacts"},
    "drive.logs": {"base", "artifacts"},
    "drive.world": {"base", "artifacts", "drive.logs"},
    "drive.navsim": {"base", "artifacts", "pipeline", "drive.logs"},
    "drive.cache": {"base", "artifacts", "pipeline", "drive.logs"},
    "drive.pdm": {"base", "artifacts", "pipeline", "drive.logs"},
    "drive.report": {"base", "artifacts", "drive.pdm"},
    "drive": set(),
}
DOMAIN = {"model", "drive.logs", "drive.world", "drive.navsim", "drive.cache", "drive.pdm", "drive.report"}
# The joins of the domain (training tasks, params, planning) above every library.
ALLOWED["tasks"] = {"base", "artifacts", "pipeline", "training", *DOMAIN}
ALLOWED["stages"] = {"base", "artifacts", "pipeline", "training", "tasks", *DOMAIN}
ALLOWED["ops"] = {"base", "artifacts", "pipeline", "training", "tasks", "stages", *DOMAIN}
ALLOWED["tests"] = set(ALLOWED)  # the tests may import everything

# The only modules of tests/ a package may import: ops/ benchmarks that build their input
# with a test fixture's writer (bench_navsim_import: a fabricated NAVSIM dataset) or time
# against a test oracle (bench_scorer: the old scorer).  No other package imports tests/.
OPS_TEST_FIXTURES = {"tests.navsim.fixture", "tests.pdm.old_scorer"}


def unit(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "drive" and len(parts) > 1 else parts[0]


def allowed(module: str, target: str) -> bool:
    a, b = unit(module), unit(target)
    if a == b:
        return True
    if b == "tests":
        return a == "ops" and target in OPS_TEST_FIXTURES
    return b in ALLOWED[a]


def modules() -> dict[str, Path]:
    out = {}
    for package in SCANNED:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imports(path: Path, known: dict[str, Path]) -> list[tuple[str, int]]:
    """(imported project module, line) for every import statement in the file, relative
    imports resolved."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    package = parts[:-1]  # the package a relative import starts from
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1]) if node.level else ""
            source = ".".join(filter(None, [base, node.module]))
            # `from pkg import sub` imports the submodule when there is one.
            names = [f"{source}.{a.name}" if f"{source}.{a.name}" in known else source for a in node.names]
        else:
            continue
        found += [(n, node.lineno) for n in names if n.split(".")[0] in SCANNED]
    return found


def graph() -> dict[str, dict[str, int]]:
    known = modules()
    return {m: {n: line for n, line in imports(p, known) if n in known and n != m} for m, p in known.items()}


def test_every_import_points_down_an_allowed_arrow():
    known = modules()
    wrong = []
    for module, path in known.items():
        for target, line in imports(path, known):
            if not allowed(module, target):
                wrong.append(f"{path.relative_to(ROOT)}:{line}: {unit(module)} imports {unit(target)} ({target})")
    wrong = sorted(set(wrong))
    assert not wrong, "upward or sideways imports:\n" + "\n".join(wrong)


def test_no_import_cycle():
    edges = graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in edges[m]:
            if state.get(n) == 1:
                cycles.append(" -> ".join(stack[stack.index(n) :] + [m, n]) if n in stack else f"{m} -> {n}")
            elif n not in state:
                visit(n, stack + [m])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


# base/sample.py, the sample contract, sits on the ground floor so that model/ and drive/
# can both import it (neither may import the other); it is the domain's, so the
# domain-free floors never import it.
SAMPLE_CONTRACT = "base.sample"
DOMAIN_FREE = {"base", "artifacts", "pipeline"}


def test_only_the_domain_imports_the_sample_contract():
    known = modules()
    wrong = sorted(
        f"{path.relative_to(ROOT)}:{line}: {module} imports {target}"
        for module, path in known.items()
        if unit(module) in DOMAIN_FREE and module != SAMPLE_CONTRACT
        for target, line in imports(path, known)
        if target == SAMPLE_CONTRACT
    )
    assert not wrong, "domain-free modules import the sample contract:\n" + "\n".join(wrong)
    importers = {unit(m) for m, p in known.items() for t, _ in imports(p, known) if t == SAMPLE_CONTRACT}
    assert {"model", "drive.cache"} <= importers  # the two sides it is shared between


def test_the_declared_test_fixtures_exist_and_are_used():
    known = modules()
    assert OPS_TEST_FIXTURES <= set(known)
    used = {t for m, p in known.items() if unit(m) == "ops" for t, _ in imports(p, known) if unit(t) == "tests"}
    assert used == OPS_TEST_FIXTURES, f"ops imports of tests/: {sorted(used)}; declared {sorted(OPS_TEST_FIXTURES)}"


@pytest.mark.parametrize("package", SCANNED)
def test_every_module_belongs_to_a_documented_unit(package):
    assert all(unit(m) in ALLOWED for m in modules() if m.split(".")[0] == package)
