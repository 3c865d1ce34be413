"""The frozen umT5 text encoder: conditioning texts -> Wan2.2's cross-attention features.

Wan2.2's DiT cross-attends (`attn2`) to umT5 features of its prompt.  The features are
made as diffusers' `WanPipeline._get_t5_prompt_embeds` makes them: the text is cleaned
(HTML entities, whitespace), tokenized with padding to `max_length` (truncated there,
`</s>` kept), run through the encoder with the attention mask, and the last hidden state
is kept for the valid tokens while every padded position is set to zero.

The encoder is either
* transformers' `UMT5EncoderModel` loaded from a local folder: the diffusers Wan2.2
  layout (`text_encoder/` beside `tokenizer/`; umT5-xxl, d_model 4096), or a
  `text_encoder` folder itself with its tokenizer files inside or in `../tokenizer`; or
* with no folder, a small randomly initialised `UMT5EncoderModel` (d_model = the
  layout's text_dim) built with the fixed seed `RANDOM_TEXT_SEED`, with ByT5's
  byte-level tokenizer (UTF-8 bytes + 3, pad 0, `</s>` 1; no vocabulary file, so it works
  offline).  Like the random VAE it is a stand-in for the data path: the real classes,
  padding and shapes, no language knowledge.

It lives beside the VAE rather than in model/: the latent cache must not depend on the
network code (its code version would then change with every model edit).
"""

from __future__ import annotations

import hashlib
import html
import json
import re
from dataclasses import dataclass
from pathlib import Path

import torch

from artifacts.hashing import sha256_file
from base.errors import UserError
from base.sample import SampleContract
from drive.cache.threads import cpu_threads

RANDOM_TEXT_SEED = 51_200
DEFAULT_CPU_THREADS = 1
# The random stand-in: 2 layers of 2 heads x 16, gated-GELU FFN of 64, at any d_model.
RANDOM_TEXT_LAYERS = 2
RANDOM_TEXT_HEADS = 2
RANDOM_TEXT_HEAD_DIM = 16
RANDOM_TEXT_FFN = 64
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "spiece.model")


def clean_text(text: str) -> str:
    """Wan's `prompt_clean` without ftfy: HTML entities twice, whitespace collapsed."""
    text = html.unescape(html.unescape(text)).strip()
    return re.sub(r"\s+", " ", text).strip()


def text_digest(text: str) -> str:
    """The key of a (cleaned) text in the cache's text table."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass
class FrozenTextEncoder:
    """An eval-mode umT5 encoder, its tokenizer and the padded length of its features."""

    model: torch.nn.Module
    tokenizer: object
    max_length: int
    source: str  # "random" or the folder it was loaded from
    digest: str  # sha256 over the encoder and tokenizer (config, weights, files)
    device: torch.device = torch.device("cpu")
    threads: int = DEFAULT_CPU_THREADS

    @property
    def dim(self) -> int:
        return int(self.model.config.d_model)

    @torch.no_grad()
    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Cleaned texts -> (features [K, max_length, dim] float32, token counts [K] int64).

        Features past a text's tokens are zero.  One text per forward: a text's features
        never depend on which other texts are encoded with it.
        """
        feats = torch.zeros(len(texts), self.max_length, self.dim, dtype=torch.float32)
        counts = torch.zeros(len(texts), dtype=torch.int64)
        with cpu_threads(self.threads if self.device.type == "cpu" else None):
            for i, text in enumerate(texts):
                tok = self.tokenizer(
                    [text],
                    padding="max_length",
                    max_length=self.max_length,
                    truncation=True,
                    add_special_tokens=True,
                    return_attention_mask=True,
                    return_tensors="pt",
                )
                ids, mask = tok["input_ids"].to(self.device), tok["attention_mask"].to(self.device)
                n = int(mask.gt(0).sum())
                hidden = self.model(input_ids=ids, attention_mask=mask).last_hidden_state
                feats[i, :n] = hidden[0, :n].float().cpu()
                counts[i] = n
        return feats.contiguous(), counts

    def describe(self) -> dict:
        # No folder path: the same weights elsewhere must give the same cache bytes.
        random = self.source == "random"
        return {
            "source": "random" if random else "pretrained",
            "digest": self.digest,
            "seed": RANDOM_TEXT_SEED if random else None,
            "class": type(self.model).__name__,
            "tokenizer": type(self.tokenizer).__name__,
            "max_length": self.max_length,
            "dim": self.dim,
            "device": self.device.type,
            "cpu_threads": self.threads if self.device.type == "cpu" else None,
        }


def random_tokenizer():
    from transformers import ByT5Tokenizer

    tok = ByT5Tokenizer(extra_ids=0)
    tok.padding_side = "right"
    return tok


def random_text_config(dim: int, vocab_size: int) -> dict:
    return dict(
        vocab_size=vocab_size,
        d_model=dim,
        d_kv=RANDOM_TEXT_HEAD_DIM,
        d_ff=RANDOM_TEXT_FFN,
        num_layers=RANDOM_TEXT_LAYERS,
        num_heads=RANDOM_TEXT_HEADS,
        relative_attention_num_buckets=32,
        relative_attention_max_distance=128,
        feed_forward_proj="gated-gelu",
        dropout_rate=0.0,
        layer_norm_epsilon=1e-6,
        pad_token_id=0,
        eos_token_id=1,
        decoder_start_token_id=0,
        tie_word_embeddings=False,
    )


def random_text_encoder_model(dim: int):
    """The seeded random `UMT5EncoderModel` and its byte-level tokenizer."""
    from transformers import UMT5Config, UMT5EncoderModel

    tok = random_tokenizer()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(RANDOM_TEXT_SEED)
        model = UMT5EncoderModel(UMT5Config(**random_text_config(dim, len(tok))))
    return model, tok


def text_encoder_folders(path: str | Path) -> tuple[Path, Path]:
    """(encoder folder, tokenizer folder) of a local pretrained folder, or a UserError."""
    root = Path(path)
    if not root.is_dir():
        raise UserError(f"text_encoder_path {root}: no such folder")
    if (root / "text_encoder" / "config.json").is_file():
        enc, candidates = root / "text_encoder", (root / "tokenizer", root / "text_encoder", root)
    elif (root / "config.json").is_file():
        enc, candidates = root, (root, root.parent / "tokenizer")
    else:
        raise UserError(f"text_encoder_path {root}: no config.json (nor text_encoder/config.json) in the folder")
    tok = next((c for c in candidates if any((c / f).is_file() for f in TOKENIZER_FILES)), None)
    if tok is None:
        raise UserError(
            f"text_encoder_path {root}: no tokenizer files ({', '.join(TOKENIZER_FILES)}) in "
            f"{' or '.join(str(c) for c in candidates)}"
        )
    return enc, tok


def check_text_encoder_path(path: str | Path, layout: SampleContract) -> None:
    """Cheap checks of a pretrained folder (no weights read), so a bad path fails before any work."""
    enc, _ = text_encoder_folders(path)
    try:
        config = json.loads((enc / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"text_encoder_path {path}: {enc / 'config.json'} is not JSON ({exc})") from None
    if config.get("model_type") not in ("umt5", "t5"):
        raise UserError(f"text_encoder_path {path}: model_type is {config.get('model_type')!r}, expected 'umt5'")
    if config.get("d_model") != layout.text_dim:
        raise UserError(
            f"text_encoder_path {path}: d_model is {config.get('d_model')}, the {layout.name} "
            f"model's text_dim is {layout.text_dim}"
        )
    if not any(enc.glob("*.safetensors")):
        raise UserError(f"text_encoder_path {path}: no .safetensors weights in {enc}")


def load_text_encoder(
    path: str | None, layout: SampleContract, device: str | torch.device = "cpu", threads: int = DEFAULT_CPU_THREADS
) -> FrozenTextEncoder:
    """The local pretrained umT5 at `path`, or the seeded random one when it is empty."""
    device = torch.device(device)
    if path:
        from transformers import AutoTokenizer, UMT5EncoderModel

        check_text_encoder_path(path, layout)
        enc, tok_dir = text_encoder_folders(path)
        try:
            model = UMT5EncoderModel.from_pretrained(str(enc), local_files_only=True, dtype=torch.float32)
            tok = AutoTokenizer.from_pretrained(str(tok_dir), local_files_only=True)
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            raise UserError(
                f"text_encoder_path {path}: cannot load UMT5EncoderModel or its tokenizer "
                f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
            ) from None
        tok.padding_side = "right"
        digest = _folder_digest(enc, tok_dir)
        source = str(Path(path).resolve())
    else:
        model, tok = random_text_encoder_model(layout.text_dim)
        digest = _random_digest(model, tok)
        source = "random"
    model.eval().requires_grad_(False).to(device)
    return FrozenTextEncoder(model, tok, layout.text_len, source, digest, device, threads)


def save_text_encoder(encoder: FrozenTextEncoder, root: str | Path) -> Path:
    """Write `encoder` in the diffusers Wan2.2 layout: root/text_encoder/, root/tokenizer/."""
    root = Path(root)
    encoder.model.save_pretrained(str(root / "text_encoder"))
    encoder.tokenizer.save_pretrained(str(root / "tokenizer"))
    return root


def _random_digest(model: torch.nn.Module, tok) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(random_text_config(int(model.config.d_model), len(tok)), sort_keys=True).encode())
    h.update(f"{type(tok).__name__}:{len(tok)}".encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to(torch.float32).cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _folder_digest(enc: Path, tok: Path) -> str:
    """The bytes of the encoder's config and weights and of the tokenizer's files."""
    h = hashlib.sha256()
    for label, folder in (("text_encoder", enc), ("tokenizer", tok)):
        for path in sorted(
            p for p in folder.iterdir() if p.is_file() and p.suffix in (".json", ".safetensors", ".model")
        ):
            h.update(f"{label}/{path.name}:{sha256_file(path)}\n".encode())
    return h.hexdigest()
