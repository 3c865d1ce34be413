"""The code version of a stage: digests of the project files its program imports.

The closure is found statically (AST), following every `import` in the program's
module and, transitively, in the project modules it reaches, including imports inside
functions.  Only project packages count; `pipeline/` is the orchestrator and never
part of a stage's code version, so editing the engine does not invalidate results.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from functools import lru_cache
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
PROJECT_PACKAGES = ("stages", "artifacts", "model", "drive", "ops")


def _root_of(package: str) -> Path | None:
    """The folder holding top-level `package`: the project, or a plugin's site."""
    if package in PROJECT_PACKAGES:
        return PROJECT_ROOT
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]).parent


def _module_file(module: str, roots: dict[str, Path]) -> Path | None:
    parts = module.split(".")
    root = roots.get(parts[0])
    if root is None:
        return None
    base = root.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _package_of(module: str, is_package: bool) -> str:
    return module if is_package else module.rpartition(".")[0]


def _statements(nodes):
    """Every statement, nested ones included (imports are statements, so expressions
    need not be visited: this is most of the speed of planning a cached run)."""
    for node in nodes:
        yield node
        for name in ("body", "orelse", "finalbody", "handlers", "cases"):
            children = getattr(node, name, None)
            if isinstance(children, list):
                yield from _statements(children)


@lru_cache(maxsize=4096)
def _imports_of(path: Path, mtime_ns: int, module: str) -> tuple[str, ...]:
    tree = ast.parse(path.read_bytes(), filename=str(path))
    package = _package_of(module, path.name == "__init__.py")
    found: set[str] = set()
    for node in _statements(tree.body):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            found.add(prefix)
            # `from pkg import sub` may name a submodule.
            found.update(f"{prefix}.{alias.name}" for alias in node.names)
    return tuple(sorted(found))


def _with_parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def closure(module: str) -> list[Path]:
    """Project source files `module` imports, transitively, itself included.

    Followed packages: the project's own, plus the program's top-level package when it
    is a plugin living outside the project."""
    roots = {p: PROJECT_ROOT for p in PROJECT_PACKAGES}
    top = module.split(".")[0]
    if top not in roots and top != "pipeline":
        root = _root_of(top)
        if root is not None:
            roots[top] = root
    seen: dict[str, Path] = {}
    frontier = [module]
    while frontier:
        name = frontier.pop()
        for candidate in _with_parents(name):
            if candidate in seen:
                continue
            path = _module_file(candidate, roots)
            if path is None:
                continue
            seen[candidate] = path
            frontier.extend(_imports_of(path, path.stat().st_mtime_ns, candidate))
    return sorted(set(seen.values()))


@lru_cache(maxsize=4096)
def _file_digest(path: Path, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _label(path: Path) -> str:
    try:
        return str(path.relative_to(PROJECT_ROOT))
    except ValueError:  # a plugin: name it from its package folder on
        parts = path.parts
        for i in range(len(parts) - 1, 0, -1):
            if not (Path(*parts[:i]) / "__init__.py").is_file():
                return str(Path(*parts[i:]))
        return str(path)


def code_version(module: str) -> dict:
    """{"digest": ..., "files": {relpath: sha256}} for the program module `module`."""
    files = {}
    for path in closure(module):
        st = path.stat()
        files[_label(path)] = _file_digest(path, st.st_mtime_ns, st.st_size)
    digest = hashlib.sha256(
        "".join(f"{k}\t{v}\n" for k, v in sorted(files.items())).encode()).hexdigest()
    return {"digest": digest, "files": files}
