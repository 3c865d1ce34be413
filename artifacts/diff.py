"""What differs between the histories of two artifacts, read from their manifests.

`diff(store, a, b)` compares the recorded fields (digest, fingerprint, program, seed...),
the params (nested tables flattened to dotted keys), the code (per file digests), the
environment and the inputs.  Where an input of the same name is a different artifact on
each side, the pair is diffed in turn, to any depth, so the answer names the chain of
input names down to what changed.
"""

from __future__ import annotations

from artifacts.manifest import identity
from artifacts.store import Store
from base.errors import UserError

FIELDS = ("digest", "fingerprint", "kind", "stage", "program", "seed", "source", "step")
SECTIONS = ("fields", "params", "code", "environment", "inputs")


def flatten(value: dict, prefix: str = "") -> dict:
    """{"a": {"b": 1}} -> {"a.b": 1}; an empty table is kept as a value."""
    out = {}
    for key, v in value.items():
        name = f"{prefix}{key}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _changed(old: dict, new: dict) -> dict:
    """Key -> {"old", "new"} for each key whose value differs (a missing key is None)."""
    return {k: {"old": old.get(k), "new": new.get(k)} for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)}


def _code(a: dict, b: dict) -> dict:
    out = _changed({k: a.get(k) for k in ("commit", "dirty")}, {k: b.get(k) for k in ("commit", "dirty")})
    if "files" in a and "files" in b:
        out.update(_changed(a["files"], b["files"]))
    elif a.get("digest") != b.get("digest"):  # per-file digests not recorded on a side
        out["digest"] = {"old": a.get("digest"), "new": b.get("digest")}
    return out


def _get(store: Store, inp: dict) -> dict | None:
    try:
        return store.get(inp["id"])
    except UserError:  # collected, or never here (a store copied in part)
        return None


def diff_manifests(store: Store, a: dict, b: dict, _memo: dict | None = None) -> dict:
    """{"a", "b", "same", "changes": {section: ...}} for two manifests."""
    memo = {} if _memo is None else _memo
    key = (a["id"], b["id"])
    if key in memo:  # a pair reached through several input paths is diffed once
        return memo[key]
    changes: dict = {
        "fields": _changed({k: a.get(k) for k in FIELDS}, {k: b.get(k) for k in FIELDS}),
        "params": _changed(flatten(a.get("params") or {}), flatten(b.get("params") or {})),
        "code": _code(a.get("code") or {}, b.get("code") or {}),
        "environment": _changed(a.get("environment") or {}, b.get("environment") or {}),
        "inputs": {},
    }
    result = {"a": identity(a), "b": identity(b), "same": False, "changes": changes}
    memo[key] = result
    ins_a = {i["name"]: i for i in a.get("inputs", [])}
    ins_b = {i["name"]: i for i in b.get("inputs", [])}
    for name in sorted(set(ins_a) | set(ins_b)):
        ia, ib = ins_a.get(name), ins_b.get(name)
        if ia is not None and ib is not None and ia["id"] == ib["id"]:
            continue
        ma = _get(store, ia) if ia else None
        mb = _get(store, ib) if ib else None
        if ma is not None and mb is not None:
            changes["inputs"][name] = diff_manifests(store, ma, mb, memo)
        else:  # added, removed, or a side no longer in the store: say what is known
            changes["inputs"][name] = {
                "a": identity(ma or ia) if ia else None,
                "b": identity(mb or ib) if ib else None,
                "missing": [s for s, i, m in (("a", ia, ma), ("b", ib, mb)) if i is not None and m is None],
            }
    result["same"] = a["id"] == b["id"] or not any(changes.values())
    return result


def diff(store: Store, ref_a: str, ref_b: str) -> dict:
    """The diff of two artifact refs (ids, STAGE:latest, STAGE:vN)."""
    return diff_manifests(store, store.get(ref_a), store.get(ref_b))


def rows(result: dict, path: tuple[str, ...] = ()) -> list[dict]:
    """The diff as flat rows {path, section, key, old, new}; `path` is the chain of input
    names from the compared pair down to the pair the row is about."""
    out = []
    changes = result.get("changes")
    if changes is None:  # an input added, removed or missing from the store
        old, new = result["a"], result["b"]
        out.append(
            {
                "path": list(path[:-1]),
                "section": "input",
                "key": path[-1],
                "old": old["ref"] if old else None,
                "new": new["ref"] if new else None,
                "missing": result.get("missing", []),
            }
        )
        return out
    if path:
        out.append(
            {
                "path": list(path[:-1]),
                "section": "input",
                "key": path[-1],
                "old": result["a"]["ref"],
                "new": result["b"]["ref"],
            }
        )
    for section in SECTIONS[:-1]:
        for key, change in changes[section].items():
            out.append({"path": list(path), "section": section, "key": key, **change})
    for name, sub in changes["inputs"].items():
        out.extend(rows(sub, (*path, name)))
    return out
