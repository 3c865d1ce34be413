"""Which torch device a process computes on, and autocast by dtype name: one meaning of
`auto`, `cpu`, `cuda`, `float32` and `bfloat16` for every stage that runs a network
(training, latent caching, evaluation, the latency benchmark).  torch is imported on
call, so importing this costs nothing."""

from __future__ import annotations

from base.errors import UserError


def pick_device(choice: str, local_rank: int = 0, where: str = "device"):
    """`auto`: this rank's GPU when CUDA is available, else the CPU."""
    import torch

    if choice == "auto":
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"{where}: 'cuda' asked for, but no CUDA device is available")
        return torch.device("cuda", local_rank)
    if choice != "cpu":
        raise UserError(f"{where}: {choice!r} is not one of ['auto', 'cpu', 'cuda']")
    return torch.device("cpu")


def autocast(device, dtype: str):
    """bf16 autocast on the device for `bfloat16`, nothing for `float32`."""
    import contextlib

    import torch

    if dtype == "float32":
        return contextlib.nullcontext()
    if dtype == "bfloat16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    raise UserError(f"dtype {dtype!r} is not one of ['float32', 'bfloat16']")
