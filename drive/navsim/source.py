"""Reading NAVSIM log pickles without executing them.

A log pickle is untrusted input: a plain `pickle.load` would run whatever callable the
file names.  The format holds only builtin containers and numpy arrays/scalars, so the
unpickler admits exactly the globals numpy itself writes (old `numpy.core` and new
`numpy._core` spellings) and refuses anything else before it is looked up.
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path

import numpy as np

from base.errors import UserError


class NavsimError(UserError):
    """NAVSIM input that cannot be converted: one line naming file, frame and key."""


# (module, name) pairs a NAVSIM pickle may reference, mapped to what they resolve to.
_NUMPY_CORE = {"multiarray": ("_reconstruct", "scalar"), "numeric": ("_frombuffer",)}
_ALLOWED: dict[tuple[str, str], object] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("__builtin__", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
}


def _numpy_global(module: str, name: str):
    from numpy._core import multiarray, numeric

    return {"multiarray": multiarray, "numeric": numeric}[module.rsplit(".", 1)[1]].__dict__[name]


for _pkg in ("numpy.core", "numpy._core"):
    for _mod, _names in _NUMPY_CORE.items():
        for _name in _names:
            _ALLOWED[(f"{_pkg}.{_mod}", _name)] = _numpy_global(f"{_pkg}.{_mod}", _name)


def _codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    # Protocol-2 pickles of numpy arrays spell their raw bytes as _codecs.encode(str, "latin1").
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is admitted only for latin1 byte strings")
    return text.encode("latin1")


_ALLOWED[("_codecs", "encode")] = _codecs_encode


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise _Refused(f"{module}.{name}") from None


class _Refused(pickle.UnpicklingError):
    pass


def load_log_pickle(path: Path) -> tuple[object, str]:
    """(the object in a NAVSIM log pickle, the file's sha256), the file read once, or
    NavsimError; nothing outside numpy runs."""
    try:
        data = Path(path).read_bytes()
        return _RestrictedUnpickler(io.BytesIO(data)).load(), hashlib.sha256(data).hexdigest()
    except _Refused as exc:
        raise NavsimError(
            f"{path}: pickle refers to {exc}, which a NAVSIM log never holds; refused without running it"
        ) from None
    except OSError as exc:
        raise NavsimError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # truncated or corrupt streams raise many types
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise NavsimError(f"{path}: not a readable log pickle ({text})") from None
