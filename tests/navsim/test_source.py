"""The restricted unpickler: numpy and builtin containers load, anything else is refused
before it is looked up, let alone run."""

from __future__ import annotations

import hashlib
import os
import pickle

import numpy as np
import pytest

from drive.navsim.source import NavsimError, load_log_pickle


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


class _Other:
    pass


def _frame():
    return {
        "token": "0123456789abcdef",
        "timestamp": 1620857000000000,
        "ego2global_rotation": np.array([1.0, 0, 0, 0]),
        "gt_names": np.array(["vehicle", "pedestrian"]),
        "flags": np.bool_(True),
        "count": np.int64(3),
        "strided": np.arange(14.0).reshape(2, 7)[:, ::2],
        "objects": np.array(["a", None], dtype=object),
        "lights": [(123, True), (456, False)],
        "ids": {"1", "2"},
    }


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_numpy_frames_load_at_every_protocol(tmp_path, protocol):
    path = tmp_path / "log.pkl"
    path.write_bytes(pickle.dumps([_frame()], protocol=protocol))
    (got,), digest = load_log_pickle(path)
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    want = _frame()
    assert got.keys() == want.keys()
    for key, value in want.items():
        if isinstance(value, np.ndarray):
            assert got[key].dtype == value.dtype and np.array_equal(got[key], value)
        else:
            assert got[key] == value


def test_a_pickle_that_imports_anything_else_is_refused_unrun(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps([{"token": "x", "payload": _Evil()}]))
    with pytest.raises(NavsimError) as err:
        load_log_pickle(path)
    assert str(err.value) == (
        f"{path}: pickle refers to posix.system, which a NAVSIM log never holds; refused without running it"
    )
    assert not (tmp_path / "pwned").exists()
    other = tmp_path / "other.pkl"
    other.write_bytes(pickle.dumps(_Other()))
    with pytest.raises(NavsimError, match=r"refers to (tests\.navsim\.)?test_source\._Other, "):
        load_log_pickle(other)


def test_codecs_encode_admits_only_latin1_bytes(tmp_path):
    import _codecs

    path = tmp_path / "codec.pkl"

    # Referencing _codecs.encode is allowed (protocol-2 numpy uses it) but calling it with
    # anything but latin1 text is refused.
    class Call:
        def __reduce__(self):
            return (_codecs.encode, ("x", "rot13"))

    path.write_bytes(pickle.dumps(Call(), protocol=2))
    with pytest.raises(NavsimError, match="not a readable log pickle"):
        load_log_pickle(path)


def test_truncated_and_missing_pickles_are_one_line_errors(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps([_frame()])[:50])
    with pytest.raises(NavsimError, match=r"cut\.pkl: not a readable log pickle"):
        load_log_pickle(path)
    with pytest.raises(NavsimError, match=r"nope\.pkl: cannot read"):
        load_log_pickle(tmp_path / "nope.pkl")
