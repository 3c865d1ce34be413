"""The latent cache: training samples encoded once, stored as memory-mapped tensors.

Modules: `contract` (sample keys, shapes, torchrl specs), `frames` (JPEG decode and
resize), `vae` (the frozen Wan2.2 VAE), `samples` (scene -> sample arrays), `shards`
(per-shard files with an atomic completion marker), `build` (distributed build and
merge), `store` (opening a merged cache).  Kept import-light: torch is imported by the
modules that need it, not here.
"""
