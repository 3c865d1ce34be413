"""The upstream graph of an artifact, down to the raw inputs' file digests."""

from __future__ import annotations

from artifacts.store import Store

# Kinds whose individual files are the raw evidence (listed with digests in lineage).
RAW_KINDS = ("log-set", "dataset")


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
            "id": m["id"],
            "ref": f"{m['stage']}:v{m['version']}",
            "kind": m["kind"],
            "stage": m["stage"],
            "version": m["version"],
            "digest": m["digest"],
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
        for inp in m.get("inputs", []):
            edges.append({"from": inp["id"], "to": m["id"], "input": inp["name"], "digest": inp["digest"]})
            frontier.append(store.get(inp["id"]))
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
