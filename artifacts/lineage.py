"""The upstream graph of an artifact, down to the raw inputs' file digests."""

from __future__ import annotations

from artifacts.manifest import identity
from artifacts.store import Store

# Kinds whose individual files are the raw evidence (listed with digests in lineage).
RAW_KINDS = ("log-set", "dataset")


def parents(m: dict) -> list[tuple[str, str]]:
    """(id, edge name) of what an artifact was built from: its inputs, and the checkpoint
    its stage resumed from (edge "resumed_from")."""
    out = [(inp["id"], inp["name"]) for inp in m.get("inputs", [])]
    resumed = (m.get("resumed_from") or {}).get("checkpoint")
    if resumed:
        out.append((resumed, "resumed_from"))
    return out


def lineage(store: Store, ref: str) -> dict:
    root = store.get(ref)
    nodes: dict[str, dict] = {}
    edges: list[dict] = []
    frontier = [root]
    while frontier:
        m = frontier.pop()
        if m["id"] in nodes:
            continue
        node = {
            **identity(m),
            "fingerprint": m["fingerprint"],
            "program": m.get("program"),
            "params": m.get("params", {}),
            "seed": m.get("seed"),
            "code": {k: m.get("code", {}).get(k) for k in ("commit", "dirty", "digest")},
            "created": m.get("created"),
            "step": m.get("step"),
            "attempts": len(m.get("attempts", [])),
            "resumed_from": m.get("resumed_from"),
        }
        if m["kind"] in RAW_KINDS:
            node["files"] = {rel: f["sha256"] for rel, f in m["files"].items() if not rel.startswith("run/")}
        nodes[m["id"]] = node
        digests = {inp["id"]: inp["digest"] for inp in m.get("inputs", [])}
        for pid, name in parents(m):
            parent = store.get(pid)
            edges.append({"from": pid, "to": m["id"], "input": name, "digest": digests.get(pid, parent["digest"])})
            frontier.append(parent)
    return {"root": root["id"], "artifacts": nodes, "edges": edges}


def to_dot(graph: dict) -> str:
    lines = ["digraph lineage {", "  rankdir=LR;", "  node [shape=box, fontname=monospace];"]
    for node in graph["artifacts"].values():
        label = f"{node['ref']}\\n{node['kind']}\\n{node['digest'][:12]}"
        style = ", style=bold" if node["id"] == graph["root"] else ""
        lines.append(f'  "{node["id"]}" [label="{label}"{style}];')
    for e in graph["edges"]:
        lines.append(f'  "{e["from"]}" -> "{e["to"]}" [label="{e["input"]}"];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def derived_ids(manifests: list[dict], root_id: str) -> dict[str, int]:
    """Id -> depth (shortest input path from `root_id`) of every artifact among
    `manifests` derived from it, at any depth; the root itself is not included."""
    children: dict[str, list[str]] = {}
    for m in manifests:
        for pid, _ in parents(m):
            children.setdefault(pid, []).append(m["id"])
    depth: dict[str, int] = {}
    frontier, d = [root_id], 0
    while frontier:  # breadth first, so the first visit is the shortest path
        d += 1
        nxt = []
        for aid in frontier:
            for child in children.get(aid, ()):
                if child not in depth and child != root_id:
                    depth[child] = d
                    nxt.append(child)
        frontier = nxt
    return depth


def downstream(store: Store, ref: str) -> dict:
    """Every artifact derived from `ref`, with the edges among them.

    Each artifact's `check` is "ok" or "corrupt" (the store's cached check: stats, and a
    re-hash only of files whose stat changed); `latest` says whether it is the highest
    version of its stage; `status` is "corrupt" when the check fails, else "current"
    (latest) or "superseded" (a newer version of its stage exists).
    """
    root = store.get(ref)
    manifests = store.all()
    depth = derived_ids(manifests, root["id"])
    newest: dict[str, int] = {}
    for m in manifests:
        newest[m["stage"]] = max(newest.get(m["stage"], 0), m["version"])
    nodes: dict[str, dict] = {}
    edges: list[dict] = []
    chosen = sorted(
        (m for m in manifests if m["id"] in depth), key=lambda m: (depth[m["id"]], m["stage"], m["version"])
    )
    for m in chosen:
        check = "corrupt" if store.check(m) else "ok"
        latest = m["version"] == newest[m["stage"]]
        nodes[m["id"]] = {
            **identity(m),
            "depth": depth[m["id"]],
            "step": m.get("step"),
            "created": m.get("created"),
            "check": check,
            "latest": latest,
            "status": "corrupt" if check == "corrupt" else "current" if latest else "superseded",
        }
        for pid, name in parents(m):
            if pid in depth or pid == root["id"]:
                edges.append({"from": pid, "to": m["id"], "input": name})
    return {"root": root["id"], "ref": f"{root['stage']}:v{root['version']}", "artifacts": nodes, "edges": edges}
