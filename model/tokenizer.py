"""Instruction tokenisation: UTF-8 bytes from the cache -> VLM token ids.

Random-init configs use a byte-level tokenizer (id = byte + offset). With a pretrained
Qwen3-VL folder that holds tokenizer files, the Qwen tokenizer is used instead.
"""

from __future__ import annotations

from pathlib import Path

import torch


def valid_bytes(instruction: torch.Tensor) -> torch.Tensor:
    """Bytes before the first zero are the text; the rest is padding."""
    return torch.cumprod((instruction != 0).long(), dim=1).bool()


class ByteTokenizer:
    def __init__(self, offset: int, pad_id: int, length: int) -> None:
        self.offset = offset
        self.pad_id = pad_id
        self.length = length

    def __call__(self, instruction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        valid = valid_bytes(instruction)[:, : self.length]
        ids = instruction[:, : self.length].long() + self.offset
        return torch.where(valid, ids, torch.full_like(ids, self.pad_id)), valid


class QwenTokenizer:
    """Decodes the bytes and runs the folder's tokenizer; right-pads/truncates to `length`."""

    def __init__(self, folder: str | Path, pad_id: int, length: int) -> None:
        from transformers import AutoTokenizer

        self.tok = AutoTokenizer.from_pretrained(str(folder))
        self.pad_id = pad_id
        self.length = length

    def __call__(self, instruction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        valid_b = valid_bytes(instruction)
        rows, masks = [], []
        for row, ok in zip(instruction.tolist(), valid_b.tolist()):
            text = bytes(b for b, keep in zip(row, ok) if keep).decode("utf-8", errors="replace")
            ids = self.tok(text, add_special_tokens=False)["input_ids"][: self.length]
            masks.append([True] * len(ids) + [False] * (self.length - len(ids)))
            rows.append(ids + [self.pad_id] * (self.length - len(ids)))
        return torch.tensor(rows, dtype=torch.long), torch.tensor(masks, dtype=torch.bool)


def has_tokenizer(folder: str | Path) -> bool:
    folder = Path(folder)
    return (folder / "tokenizer_config.json").exists() or (folder / "tokenizer.json").exists()
