"""Auditing over hand-built stores: what was derived from an artifact, and what differs
between two artifacts' histories."""

from __future__ import annotations

import uuid

import pytest

from artifacts.diff import diff, flatten, rows
from artifacts.lineage import derived_ids, downstream
from artifacts.store import Store
from base.errors import UserError


def _inp(name: str, m: dict) -> dict:
    return {k: m[k] for k in ("id", "kind", "stage", "version", "digest")} | {"name": name}


def commit(store: Store, tmp_path, stage: str, content: bytes, *, kind="dataset", inputs=None, **record):
    src = tmp_path / f"src-{uuid.uuid4().hex}"  # moved into the store by the commit
    src.mkdir()
    (src / "data.bin").write_bytes(content)
    record = {
        "program": record.pop("program", f"p_{stage}"),
        "params": record.pop("params", {}),
        "seed": record.pop("seed", 0),
        "code": record.pop("code", {"commit": "c1", "dirty": False, "digest": "d", "files": {"stages/x.py": "1" * 64}}),
        "environment": record.pop("environment", {"torch": "2.5.0", "device": "cpu", "world_size": 2}),
        "inputs": [_inp(n, m) for n, m in sorted((inputs or {}).items())],
        **record,
    }
    m, created = store.commit(src, kind=kind, stage=stage, fingerprint=f"fp-{stage}-{content.hex()}", record=record)
    assert created
    return m


@pytest.fixture
def graph(tmp_path):
    """raw -> a -> c <- b <- raw, c -> d; a second raw version feeds a:v2; e stands apart."""
    store = Store(tmp_path / "s")
    made = tmp_path / "made"
    made.mkdir()
    raw = commit(store, made, "raw", b"logs-1", kind="log-set")
    raw2 = commit(store, made, "raw", b"logs-2", kind="log-set")
    a = commit(store, made, "a", b"a1", inputs={"logs": raw})
    b = commit(store, made, "b", b"b1", inputs={"logs": raw})
    c = commit(store, made, "c", b"c1", kind="checkpoint", inputs={"left": a, "right": b})
    d = commit(store, made, "d", b"d1", kind="report", inputs={"model": c})
    a2 = commit(store, made, "a", b"a2", inputs={"logs": raw2})
    e = commit(store, made, "e", b"e1")
    return store, dict(raw=raw, raw2=raw2, a=a, b=b, c=c, d=d, a2=a2, e=e)


def test_downstream_lists_every_derived_artifact_with_depth_and_status(graph):
    store, m = graph
    # Damage c after the fact: its cached check sees the size change.
    (store.path_of(m["c"]["id"]) / "data.bin").write_bytes(b"tampered!")
    g = downstream(store, "raw:v1")
    assert g["root"] == m["raw"]["id"] and g["ref"] == "raw:v1"
    nodes = g["artifacts"]
    assert list(nodes) == [m["a"]["id"], m["b"]["id"], m["c"]["id"], m["d"]["id"]]  # by depth, stage, version
    assert {nodes[m[k]["id"]]["depth"] for k in "ab"} == {1} and nodes[m["c"]["id"]]["depth"] == 2
    assert nodes[m["d"]["id"]]["depth"] == 3
    a, b, c, d = (nodes[m[k]["id"]] for k in "abcd")
    assert (a["check"], a["latest"], a["status"]) == ("ok", False, "superseded")  # a:v2 exists
    assert (b["check"], b["latest"], b["status"]) == ("ok", True, "current")
    assert (c["check"], c["status"]) == ("corrupt", "corrupt")
    assert (d["ref"], d["kind"], d["digest"], d["status"]) == ("d:v1", "report", m["d"]["digest"], "current")
    assert sorted((e["input"], e["from"], e["to"]) for e in g["edges"]) == sorted(
        [
            ("logs", m["raw"]["id"], m["a"]["id"]),
            ("logs", m["raw"]["id"], m["b"]["id"]),
            ("left", m["a"]["id"], m["c"]["id"]),
            ("right", m["b"]["id"], m["c"]["id"]),
            ("model", m["c"]["id"], m["d"]["id"]),
        ]
    )
    assert list(downstream(store, "raw:v2")["artifacts"]) == [m["a2"]["id"]]
    assert downstream(store, "d:v1")["artifacts"] == {} and downstream(store, "e:latest")["edges"] == []
    with pytest.raises(UserError, match="no artifact raw:v7"):
        downstream(store, "raw:v7")


def test_downstream_reads_the_store_listing_once(graph, monkeypatch):
    store, m = graph
    calls = []
    real = store.all
    monkeypatch.setattr(store, "all", lambda: calls.append(1) or real())
    assert len(downstream(store, "raw:v1")["artifacts"]) == 4 and len(calls) == 1


def test_derived_ids_excludes_the_root_and_unrelated(graph):
    store, m = graph
    ids = derived_ids(store.all(), m["b"]["id"])
    assert ids == {m["c"]["id"]: 1, m["d"]["id"]: 2}


def test_flatten_nested_params():
    assert flatten({"a": {"b": 1, "c": {"d": [1, 2]}}, "e": {}, "f": "x"}) == {
        "a.b": 1,
        "a.c.d": [1, 2],
        "e": {},
        "f": "x",
    }


def test_diff_names_params_code_environment_and_fields(tmp_path):
    store = Store(tmp_path / "s")
    code1 = {"commit": "c1", "dirty": False, "digest": "d1", "files": {"s/a.py": "a" * 64, "s/b.py": "b" * 64}}
    code2 = {
        "commit": "c2",
        "dirty": False,
        "digest": "d2",
        "files": {"s/a.py": "a" * 64, "s/b.py": "c" * 64, "s/n.py": "n" * 64},
    }
    env1 = {"torch": "2.5.0", "device": "cpu", "world_size": 2, "host": "h"}
    env2 = {"torch": "2.6.0", "device": "cpu", "world_size": 4, "host": "h"}
    p1 = {"lr": 0.01, "opt": {"betas": [0.9, 0.99], "eps": 1e-8}, "steps": 10}
    p2 = {"lr": 0.01, "opt": {"betas": [0.9, 0.95], "eps": 1e-8}, "steps": 10, "warmup": 5}
    x = commit(store, tmp_path, "t", b"1", params=p1, code=code1, environment=env1, seed=0)
    y = commit(store, tmp_path, "t", b"2", params=p2, code=code2, environment=env2, seed=3, program="other")
    res = diff(store, "t:v1", "t:v2")
    assert not res["same"] and res["a"]["ref"] == "t:v1" and res["b"]["id"] == y["id"]
    ch = res["changes"]
    assert ch["params"] == {"opt.betas": {"old": [0.9, 0.99], "new": [0.9, 0.95]}, "warmup": {"old": None, "new": 5}}
    assert ch["code"] == {
        "commit": {"old": "c1", "new": "c2"},
        "s/b.py": {"old": "b" * 64, "new": "c" * 64},
        "s/n.py": {"old": None, "new": "n" * 64},
    }
    assert ch["environment"] == {"torch": {"old": "2.5.0", "new": "2.6.0"}, "world_size": {"old": 2, "new": 4}}
    assert set(ch["fields"]) == {"digest", "fingerprint", "program", "seed"}
    assert ch["fields"]["seed"] == {"old": 0, "new": 3} and ch["fields"]["digest"]["old"] == x["digest"]
    assert ch["inputs"] == {}
    same = diff(store, "t:v1", x["id"])
    assert same["same"] and rows(same) == [] and not any(same["changes"].values())


def test_diff_recurses_into_changed_inputs_with_their_path(graph, tmp_path):
    store, m = graph
    made = tmp_path / "made2"
    made.mkdir()
    # A second b from different params, then c and d over it: d:v1 vs d:v2 differ only
    # through model -> right -> params.
    b2 = commit(store, made, "b", b"b2", inputs={"logs": m["raw"]}, params={"opt": {"lr": 0.1}})
    c2 = commit(store, made, "c", b"c2", kind="checkpoint", inputs={"left": m["a"], "right": b2})
    commit(store, made, "d", b"d2", kind="report", inputs={"model": c2})
    res = diff(store, "d:v1", "d:latest")
    ch = res["changes"]
    assert ch["params"] == {} and ch["code"] == {} and ch["environment"] == {}
    assert list(ch["inputs"]) == ["model"]
    model = ch["inputs"]["model"]
    assert (model["a"]["ref"], model["b"]["ref"]) == ("c:v1", "c:v2")
    assert list(model["changes"]["inputs"]) == ["right"]  # left is the same artifact
    right = model["changes"]["inputs"]["right"]
    assert right["changes"]["params"] == {"opt.lr": {"old": None, "new": 0.1}} and right["changes"]["inputs"] == {}
    flat = [(tuple(r["path"]), r["section"], r["key"], r["old"], r["new"]) for r in rows(res)]
    assert [r for r in flat if r[1] in ("input", "params")] == [
        ((), "input", "model", "c:v1", "c:v2"),
        (("model",), "input", "right", "b:v1", "b:v2"),
        (("model", "right"), "params", "opt.lr", None, 0.1),
    ]
    assert {r[1] for r in flat} == {"input", "params", "fields"}


def test_diff_reports_added_removed_and_collected_inputs(graph, tmp_path):
    store, m = graph
    made = tmp_path / "made3"
    made.mkdir()
    only_left = commit(store, made, "z", b"z1", inputs={"left": m["a"], "gone": m["e"]})
    commit(store, made, "z", b"z2", inputs={"left": m["a"], "extra": m["b"]})
    store.delete(m["e"]["id"])
    res = diff(store, only_left["id"], "z:v2")
    ins = res["changes"]["inputs"]
    assert set(ins) == {"gone", "extra"}
    assert ins["gone"]["a"]["ref"] == "e:v1" and ins["gone"]["b"] is None and ins["gone"]["missing"] == ["a"]
    assert ins["extra"]["a"] is None and ins["extra"]["b"]["id"] == m["b"]["id"] and ins["extra"]["missing"] == []
    flat = [(r["section"], r["key"], r["old"], r["new"]) for r in rows(res) if r["section"] == "input"]
    assert flat == [("input", "extra", None, "b:v1"), ("input", "gone", "e:v1", None)]


def test_cli_diff_and_filters_in_process(graph, cli):
    store, m = graph
    s = store.root
    res = cli("artifacts", "--derived-from", "b:v1", "--json", "--store", s)
    assert res.rc == 0, res.err
    assert [a["id"] for a in res.json()] == [m["c"]["id"], m["d"]["id"]]
    res = cli("artifacts", "--derived-from", "raw:v2", "--store", s)
    assert res.rc == 0 and res.out.split()[:2] == [m["a2"]["id"], "a:v2"] and res.out.count("\n") == 1
    res = cli("lineage", "raw:v1", "--downstream", "--store", s)
    assert res.rc == 0 and "derived from raw:v1" in res.out and "left=a:v1, right=b:v1" in res.out
    bad = cli("lineage", "raw:v1", "--downstream", "--dot", "--store", s)
    assert bad.rc == 2 and bad.err.count("\n") == 1 and "--dot" in bad.err and "--downstream" in bad.err
    res = cli("diff", "a:v1", "a:v2", "--store", s)
    assert res.rc == 0 and "logs" in res.out and "raw:v1" in res.out and "raw:v2" in res.out
    res = cli("diff", "a:v1", "a:v1", "--store", s)
    assert res.rc == 0 and res.out.rstrip().endswith("no differences")
    bad = cli("diff", "a:v1", "a:v9", "--store", s)
    assert bad.rc == 2 and bad.err == f"error: no artifact a:v9 in store {s}\n"
