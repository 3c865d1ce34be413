"""The code version of a stage: digests of the project files its program imports.

The closure is found statically (AST), following every `import` in the program's
module and, transitively, in the project modules it reaches, including imports inside
functions.  Only the packages the site declares count (`brainwam.packages` entry
points, see pipeline.site), plus the program's own top-level package; `pipeline/` is the
orchestrator and never part of a stage's code version, so editing the engine does not
invalidate results.

Parsing every file of every closure is most of what a fully cached rerun costs, so each
file's imports and digest are remembered in a `CodeIndex` (a JSON file in the store)
under its size and mtime, as git's index does: a file whose mtime is within `RACY_S` of
the moment it was read is never remembered, since it could change again unseen.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import json
import os
import time
from pathlib import Path

from base.errors import UserError
from pipeline import site

PROJECT_ROOT = Path(__file__).resolve().parent.parent
INDEX_FORMAT = 1
RACY_S = 2.0


def _root_of(package: str) -> Path | None:
    """The folder holding top-level `package`: the project, or a plugin's site."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]).parent


@functools.cache
def declared_roots() -> dict[str, Path]:
    """Top-level package -> the folder holding it, for every package the site declares
    part of a stage's code version (entry point group `brainwam.packages`)."""
    declared = site.declared(site.PACKAGES).values()
    if not declared and site.declared(site.PROGRAMS):
        # Programs registered but no packages: metadata installed before the group existed.
        # Going on would leave most files out of every code version, so cached results
        # would survive code changes.
        raise UserError(
            f"no packages declared under the entry point group {site.PACKAGES!r} while programs are: "
            "the installed package metadata is stale; reinstall (bash ops/setup.sh, or pip install -e .)"
        )
    roots = {}
    for package in declared:
        root = _root_of(package)
        if root is not None:
            roots[package] = root
    return roots


def _module_file(module: str, roots: dict[str, Path]) -> Path | None:
    parts = module.split(".")
    root = roots.get(parts[0])
    if root is None:
        return None
    base = os.path.join(root, *parts)
    for candidate in (os.path.join(base, "__init__.py"), base + ".py"):
        if os.path.isfile(candidate):
            return Path(candidate)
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


def _imports_in(source: bytes, path: Path, module: str) -> list[str]:
    tree = ast.parse(source, filename=str(path))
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
    return sorted(found)


class CodeIndex:
    """Each source file's imports and sha256, keyed by path, module, size and mtime;
    kept in `path` (a JSON file) when one is given, in memory otherwise."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self.entries: dict[str, dict] = {}
        self.dirty = False
        self.resolved: dict[tuple[str, str], Path | None] = {}  # (module, root) -> file, this process
        if path is not None:
            try:
                data = json.loads(path.read_text())
                if data.get("format") == INDEX_FORMAT:
                    self.entries = data["files"]
            except (OSError, ValueError, KeyError, AttributeError):
                pass  # a missing or damaged index is rebuilt from the sources

    def lookup(self, path: Path, module: str) -> dict:
        st = path.stat()
        key = str(path)
        stamp = [module, st.st_size, st.st_mtime_ns]
        entry = self.entries.get(key)
        if entry is not None and entry["stamp"] == stamp:
            return entry
        source = path.read_bytes()
        entry = {
            "stamp": stamp,
            "imports": _imports_in(source, path, module),
            "sha256": hashlib.sha256(source).hexdigest(),
        }
        if time.time() - st.st_mtime_ns / 1e9 > RACY_S:
            self.entries[key] = entry
            self.dirty = True
        elif self.entries.pop(key, None) is not None:  # stale, and too fresh to replace
            self.dirty = True
        return entry

    def save(self) -> None:
        if self.path is None or not self.dirty:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"format": INDEX_FORMAT, "files": self.entries}))
        os.replace(tmp, self.path)  # concurrent runs: the last complete index wins
        self.dirty = False


def _with_parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def _closure(module: str, index: CodeIndex) -> dict[str, Path]:
    """Module name -> source file of everything `module` imports, transitively."""
    roots = dict(declared_roots())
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
            key = (candidate, str(roots.get(candidate.split(".")[0])))
            if key not in index.resolved:
                index.resolved[key] = _module_file(candidate, roots)
            path = index.resolved[key]
            if path is None:
                continue
            seen[candidate] = path
            frontier.extend(index.lookup(path, candidate)["imports"])
    return seen


def closure(module: str, index: CodeIndex | None = None) -> list[Path]:
    """Project source files `module` imports, transitively, itself included.

    Followed packages: those the site declares, plus the program's top-level package
    when it is a plugin that declares none."""
    return sorted(set(_closure(module, index if index is not None else CodeIndex()).values()))


def _label(path: Path) -> str:
    try:
        return str(path.relative_to(PROJECT_ROOT))
    except ValueError:  # a plugin: name it from its package folder on
        parts = path.parts
        for i in range(len(parts) - 1, 0, -1):
            if not (Path(*parts[:i]) / "__init__.py").is_file():
                return str(Path(*parts[i:]))
        return str(path)


def code_version(module: str, index: CodeIndex | None = None) -> dict:
    """{"digest": ..., "files": {relpath: sha256}} for the program module `module`."""
    index = index if index is not None else CodeIndex()
    files = {_label(path): index.lookup(path, name)["sha256"] for name, path in _closure(module, index).items()}
    digest = hashlib.sha256("".join(f"{k}\t{v}\n" for k, v in sorted(files.items())).encode()).hexdigest()
    return {"digest": digest, "files": files}
