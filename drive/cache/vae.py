"""The frozen video VAE that turns camera clips into normalised Wan2.2 latents.

Either diffusers' `AutoencoderKLWan` loaded from a local pretrained folder (the Wan2.2
VAE, or a pipeline folder with a `vae/` subfolder), or - when no folder is named - a
small randomly initialised Wan2.2-style VAE (48 latent channels, 2x2 pixel patchify +
three 2x spatial and two 2x temporal downsamplings: 16x spatial, 4x temporal) built with
the fixed seed `RANDOM_VAE_SEED`, so every run of the embedded default encodes with the
same weights.  A random VAE has no trained latents statistics; its per-channel
`latents_mean`/`latents_std` are measured once on a fixed, seeded calibration set of
smooth random clips, so normalised latents have roughly unit scale like the real ones.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from base.errors import UserError
from base.sample import LATENT_CHANNELS, SPATIAL_FACTOR, TEMPORAL_FACTOR, SampleContract
from drive.cache.threads import cpu_threads

RANDOM_VAE_SEED = 22_050
# CPU convolutions split their sums by thread count, so the bytes of a latent depend on
# it; encoding with a fixed count keeps caches identical across machines.
DEFAULT_CPU_THREADS = 1
RANDOM_VAE_BASE_DIM = 8
CALIBRATION_CLIPS = 4


@dataclass
class FrozenVae:
    """An eval-mode VAE plus the statistics that normalise its latents."""

    model: torch.nn.Module
    mean: torch.Tensor  # [48]
    std: torch.Tensor  # [48]
    source: str  # "random" or the folder it was loaded from
    digest: str  # sha256 over config + weights + statistics
    device: torch.device = torch.device("cpu")
    threads: int = DEFAULT_CPU_THREADS

    @torch.no_grad()
    def encode(self, clips: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 RGB clips [B, F, H, W, 3] -> float32 normalised latents [B, 48, T, h, w].

        Uses the posterior mean (no sampling): the cache is a deterministic function of
        its inputs.
        """
        x = torch.as_tensor(clips)
        if x.dtype != torch.uint8 or x.ndim != 5 or x.shape[-1] != 3:
            raise ValueError(f"clips must be uint8 [B, F, H, W, 3], got {x.dtype} {list(x.shape)}")
        pixels = x.to(self.device).permute(0, 4, 1, 2, 3).to(torch.float32).div_(127.5).sub_(1.0)
        with cpu_threads(self.threads if self.device.type == "cpu" else None):
            z = self.model.encode(pixels).latent_dist.mode()
        mean = self.mean.to(self.device).view(1, -1, 1, 1, 1)
        std = self.std.to(self.device).view(1, -1, 1, 1, 1)
        return ((z - mean) / std).cpu().contiguous()

    def describe(self) -> dict:
        # No folder path: the same weights elsewhere must give the same cache bytes.
        random = self.source == "random"
        return {
            "source": "random" if random else "pretrained",
            "digest": self.digest,
            "seed": RANDOM_VAE_SEED if random else None,
            "device": self.device.type,
            "cpu_threads": self.threads if self.device.type == "cpu" else None,
        }


def random_vae_config() -> dict:
    return dict(
        base_dim=RANDOM_VAE_BASE_DIM,
        z_dim=LATENT_CHANNELS,
        in_channels=12,
        out_channels=12,
        is_residual=True,
        patch_size=2,
        dim_mult=[1, 1, 1, 1],
        num_res_blocks=1,
        scale_factor_spatial=SPATIAL_FACTOR,
        scale_factor_temporal=TEMPORAL_FACTOR,
        temperal_downsample=[False, True, True],
        latents_mean=[0.0] * LATENT_CHANNELS,
        latents_std=[1.0] * LATENT_CHANNELS,
    )


def load_vae(
    vae_path: str | None, layout: SampleContract, device: str | torch.device = "cpu", threads: int = DEFAULT_CPU_THREADS
) -> FrozenVae:
    """The local pretrained VAE at `vae_path`, or the seeded random one when it is empty."""
    from diffusers import AutoencoderKLWan

    device = torch.device(device)
    if vae_path:
        model = _load_pretrained(AutoencoderKLWan, Path(vae_path))
        cfg = model.config
        if int(cfg.z_dim) != LATENT_CHANNELS:
            raise UserError(f"vae_path {vae_path}: z_dim {cfg.z_dim}, expected {LATENT_CHANNELS} (Wan2.2 VAE)")
        mean = torch.tensor(cfg.latents_mean, dtype=torch.float32)
        std = torch.tensor(cfg.latents_std, dtype=torch.float32)
        source = str(Path(vae_path).resolve())
    else:
        # fork_rng: seed the module init without disturbing the caller's global RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(RANDOM_VAE_SEED)
            model = AutoencoderKLWan(**random_vae_config())
        model.eval().requires_grad_(False).to(device)
        with cpu_threads(threads if device.type == "cpu" else None):
            mean, std = _calibrate(model, layout, device)
        source = "random"
    model.eval().requires_grad_(False).to(device)
    mean, std = mean.cpu(), std.cpu()
    if mean.numel() != LATENT_CHANNELS or std.numel() != LATENT_CHANNELS:
        raise UserError(f"vae_path {vae_path}: latents_mean/std must have {LATENT_CHANNELS} entries")
    return FrozenVae(model, mean, std, source, _digest(model, mean, std), device, threads)


def _load_pretrained(cls, path: Path):
    if not path.is_dir():
        raise UserError(f"vae_path {path}: no such folder")
    if (path / "config.json").is_file():
        folder, sub = path, None
    elif (path / "vae" / "config.json").is_file():
        folder, sub = path, "vae"
    else:
        raise UserError(f"vae_path {path}: no config.json (nor vae/config.json) in the folder")
    try:
        return cls.from_pretrained(folder, subfolder=sub, local_files_only=True, torch_dtype=torch.float32)
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"vae_path {path}: cannot load AutoencoderKLWan: {str(exc).splitlines()[0]}") from exc


@torch.no_grad()
def _calibrate(
    model: torch.nn.Module, layout: SampleContract, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel latent mean/std on seeded smooth random clips at the layout's size."""
    gen = torch.Generator().manual_seed(RANDOM_VAE_SEED)
    h, w = layout.frame_hw
    f = layout.clip_frames
    coarse = torch.rand(CALIBRATION_CLIPS * f, 3, max(h // 8, 1), max(w // 8, 1), generator=gen)
    smooth = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)
    pixels = smooth.view(CALIBRATION_CLIPS, f, 3, h, w).permute(0, 2, 1, 3, 4) * 2 - 1
    z = model.encode(pixels.to(device)).latent_dist.mode().cpu()
    flat = z.transpose(0, 1).reshape(LATENT_CHANNELS, -1)
    return flat.mean(dim=1), flat.std(dim=1).clamp_min(1e-6)


def _digest(model: torch.nn.Module, mean: torch.Tensor, std: torch.Tensor) -> str:
    h = hashlib.sha256()
    # Private config entries (e.g. `_use_default_values`, built from a set) vary between
    # processes; only the public ones describe the model.
    public = {k: v for k, v in dict(model.config).items() if not k.startswith("_")}
    h.update(json.dumps(public, sort_keys=True, default=str).encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to(torch.float32).cpu().contiguous().numpy().tobytes())
    h.update(mean.numpy().tobytes())
    h.update(std.numpy().tobytes())
    return h.hexdigest()
