"""Each rank's random state: seeding it from (seed, rank, step), capturing and restoring it.

The loop seeds the process-global generators (torch, numpy, python) and this rank's own
stream from the run's seed, and a checkpoint keeps their exact states, with the data
position, as per-rank tensors: a resume on the same world size continues bit for bit.
"""

from __future__ import annotations

import random
from typing import Any

from base.seeds import derive_seed
from training.data import DataSource


def seed_globals(seed: int, rank: int, step: int) -> None:
    """Seed the process-global RNGs that library code may still draw from."""
    import numpy as np
    import torch

    torch.manual_seed(derive_seed(seed, "torch-global", rank, step))
    np.random.seed(derive_seed(seed, "numpy-global", rank, step) % 2**32)
    random.seed(derive_seed(seed, "python-global", rank, step))


def stream_seed(seed: int, rank: int, step: int) -> int:
    return derive_seed(seed, "rank-stream", rank, step)


def capture_rank_state(stream, data: DataSource) -> dict[str, Any]:
    """This rank's RNG states and data position as tensors (for per-rank keys)."""
    import numpy as np
    import torch

    _, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "rng.torch": torch.get_rng_state(),
        "rng.stream": stream.get_state(),
        "rng.numpy_keys": torch.from_numpy(np_keys.astype(np.int64)),
        "rng.numpy_meta": torch.tensor([np_pos, np_has_gauss, np_gauss], dtype=torch.float64),
        "rng.python": torch.tensor(py_internal, dtype=torch.int64),
        "rng.python_meta": torch.tensor([py_version, py_gauss is not None, py_gauss or 0.0], dtype=torch.float64),
    }
    if torch.cuda.is_available():
        state["rng.cuda"] = torch.cuda.get_rng_state()
    for key, value in data.state_dict().items():
        state[f"data.{key}"] = torch.tensor(int(value), dtype=torch.int64)
    return state


def restore_rank_state(state: dict[str, Any], stream, data: DataSource) -> None:
    import numpy as np
    import torch

    torch.set_rng_state(state["rng.torch"])
    stream.set_state(state["rng.stream"])
    meta = state["rng.numpy_meta"].tolist()
    np.random.set_state(
        ("MT19937", state["rng.numpy_keys"].numpy().astype(np.uint32), int(meta[0]), int(meta[1]), meta[2])
    )
    py_meta = state["rng.python_meta"].tolist()
    random.setstate((int(py_meta[0]), tuple(state["rng.python"].tolist()), py_meta[2] if py_meta[1] else None))
    if "rng.cuda" in state:
        torch.cuda.set_rng_state(state["rng.cuda"])
    data.load_state_dict({k[len("data.") :]: int(v) for k, v in state.items() if k.startswith("data.")})
