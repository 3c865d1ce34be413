"""A model artifact on disk: `model.json` (how to rebuild it) + `model.safetensors` (weights).

Every stage that hands a model to another (training stages write, eval and bench read)
goes through `save_model` / `load_model`, so the two sides cannot drift apart.

`model.json`:

    {"format": 1, "config": "tiny", "variant": "brainwam",
     "build": {"seed": 0, ...},            # the keyword arguments given to model.build
     "model_config": {...},                # the full ModelConfig, field by field
     "tensors": N, "parameters": P, "extra": {...}}

The full config is recorded so that a model trained with overridden fields is rebuilt
exactly; `config` and `variant` are its names, checked against the recorded fields.

`network` names the architecture; absent, it is `brainwam` (every BrainWAM artifact, old
and new, is written without it).  The ego-status MLP baseline (`model.ego_mlp`):

    {"format": 1, "network": "ego_status_mlp",
     "build": {"seed": 0},
     "model_config": {"hidden": 512, "hidden_layers": 3, "history": false, ...},  # EgoMLPConfig
     "tensors": N, "parameters": P, "extra": {...}}

Its input statistics are buffers in the weights file.  Readers say which network they
take (`network=`, default `brainwam`), so an MLP handed to a BrainWAM input is refused in
one line naming the key, not half-loaded.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any

from base.errors import UserError

MODEL_JSON = "model.json"
MODEL_WEIGHTS = "model.safetensors"
FORMAT = 1
BUILD_KEYS = ("seed", "pretrained_video", "pretrained_vlm")
BRAINWAM = "brainwam"
EGO_MLP = "ego_status_mlp"
NETWORKS = (BRAINWAM, EGO_MLP)
EGO_MLP_BUILD_KEYS = ("seed",)


def _plain(value: Any) -> Any:
    """A dataclass tree as JSON-ready lists and dicts."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def _tupled(value: Any) -> Any:
    return tuple(_tupled(v) for v in value) if isinstance(value, list) else value


def config_from_dict(data: dict, cls: type, where: str):
    """Rebuild a (nested, frozen) config dataclass from `_plain` output; unknown keys fail."""
    if not isinstance(data, dict):
        raise UserError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r}")
    kwargs = {}
    for key, value in data.items():
        hint = hints.get(key)
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[key] = config_from_dict(value, hint, f"{where}.{key}")
        else:
            kwargs[key] = _tupled(value)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise UserError(f"{where}: {e}") from None


def save_model(
    out_dir: str | Path, model, config_name: str, variant: str, *, extra: dict | None = None, **build_kwargs
) -> Path:
    """Write `model.safetensors` and `model.json` into `out_dir` (atomically); returns out_dir.

    `build_kwargs` are the arguments `model.build` was called with besides config and
    variant (seed, pretrained folders); they are recorded and reused by `load_model`.
    """
    from safetensors.torch import save

    from artifacts.atomic import write_bytes, write_json
    from model.configs import variant_name

    bad = sorted(set(build_kwargs) - set(BUILD_KEYS))
    if bad:
        raise TypeError(f"save_model: unknown build argument {bad[0]!r} (use {', '.join(BUILD_KEYS)})")
    if variant_name(model.cfg) != variant:
        raise ValueError(f"save_model: variant {variant!r} given, the model is {variant_name(model.cfg)!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # Clone so tied or strided tensors serialise as plain, independent storages.
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    build = {k: (str(v) if isinstance(v, Path) else v) for k, v in build_kwargs.items()}
    build.setdefault("seed", int(getattr(model, "seed", 0)))
    write_bytes(out / MODEL_WEIGHTS, save(state))
    write_json(
        out / MODEL_JSON,
        {
            "format": FORMAT,
            "config": config_name,
            "variant": variant,
            "build": build,
            "model_config": _plain(model.cfg),
            "tensors": len(state),
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "extra": dict(extra or {}),
        },
    )
    return out


def save_ego_mlp(out_dir: str | Path, net, *, seed: int = 0, extra: dict | None = None) -> Path:
    """Write an ego-status MLP (`model.ego_mlp.EgoStatusMLP`) as a model artifact; returns out_dir."""
    from safetensors.torch import save

    from artifacts.atomic import write_bytes, write_json

    if getattr(net, "network", None) != EGO_MLP:
        raise ValueError(f"save_ego_mlp: expected an EgoStatusMLP, got {type(net).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in net.state_dict().items()}
    write_bytes(out / MODEL_WEIGHTS, save(state))
    write_json(
        out / MODEL_JSON,
        {
            "format": FORMAT,
            "network": EGO_MLP,
            "build": {"seed": int(seed)},
            "model_config": _plain(net.cfg),
            "tensors": len(state),
            "parameters": int(sum(p.numel() for p in net.parameters())),
            "extra": dict(extra or {}),
        },
    )
    return out


def _root(artifact) -> Path:
    return Path(getattr(artifact, "path", artifact))


def network_of(meta: dict) -> str:
    """The network a model.json describes (no key: brainwam, as every BrainWAM artifact)."""
    return meta.get("network", BRAINWAM)


def read_model_json(artifact, network: str | None = BRAINWAM) -> dict:
    """The validated `model.json` of a model artifact (a folder or an InputArtifact).

    `network`: the one the caller takes (None: any of NETWORKS)."""
    path = _root(artifact) / MODEL_JSON
    if not path.is_file():
        raise UserError(f"model artifact {path.parent}: no {MODEL_JSON}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e.msg if hasattr(e, 'msg') else e})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: expected an object")
    if meta.get("format") != FORMAT:
        raise UserError(f"{path}: key 'format' is {meta.get('format')!r}, expected {FORMAT}")
    net = network_of(meta)
    if net not in NETWORKS:
        raise UserError(f"{path}: key 'network' is {net!r}, expected one of {list(NETWORKS)}")
    if network is not None and net != network:
        raise UserError(f"{path}: key 'network' is {net!r}, this input takes a {network!r} model")
    needed = (("build", dict), ("model_config", dict))
    if net == BRAINWAM:
        needed = (("config", str), ("variant", str), *needed)
    for key, typ in needed:
        if not isinstance(meta.get(key), typ):
            raise UserError(f"{path}: key {key!r} missing or not a {typ.__name__}")
    allowed = BUILD_KEYS if net == BRAINWAM else EGO_MLP_BUILD_KEYS
    bad = sorted(set(meta["build"]) - set(allowed))
    if bad:
        raise UserError(f"{path}: unknown key 'build.{bad[0]}' (use {', '.join(allowed)})")
    return meta


def model_config(artifact):
    """The exact ModelConfig a model artifact was trained with."""
    from model.configs import ModelConfig, variant_name, with_legacy_fields

    meta = read_model_json(artifact)
    where = f"{_root(artifact) / MODEL_JSON}: model_config"
    fields = with_legacy_fields(meta["model_config"])  # the fields it predates, as it was trained
    cfg = config_from_dict(fields, ModelConfig, where)
    if variant_name(cfg) != meta["variant"]:
        raise UserError(f"{where}: fields make variant {variant_name(cfg)!r}, key 'variant' says {meta['variant']!r}")
    if cfg.name != meta["config"]:
        raise UserError(f"{where}: name is {cfg.name!r}, key 'config' says {meta['config']!r}")
    return cfg


def ego_mlp_config(artifact):
    """The exact EgoMLPConfig an ego-status MLP artifact was trained with."""
    from model.ego_mlp import EgoMLPConfig

    meta = read_model_json(artifact, EGO_MLP)
    where = f"{_root(artifact) / MODEL_JSON}: model_config"
    cfg = config_from_dict(meta["model_config"], EgoMLPConfig, where)
    cfg.check(where)
    return cfg


def load_model(artifact, device=None, network: str | None = BRAINWAM):
    """Rebuild the model recorded in an artifact folder and load its weights (eval mode).

    `network`: the one the caller takes (None: whichever model.json names)."""
    root = _root(artifact)
    meta = read_model_json(root, network)
    net = _build_ego_mlp(root, meta) if network_of(meta) == EGO_MLP else _build_brainwam(root, meta)
    _load_weights(net, root / MODEL_WEIGHTS)
    net.eval()
    if device is not None:
        net = net.to(device)
    return net


def _build_ego_mlp(root: Path, meta: dict):
    from model.ego_mlp import build_ego_mlp

    return build_ego_mlp(ego_mlp_config(root), seed=int(meta["build"].get("seed", 0)))


def _build_brainwam(root: Path, meta: dict):
    import model as model_pkg

    cfg = model_config(root)
    build = dict(meta["build"])
    for key in ("pretrained_video", "pretrained_vlm"):
        folder = build.get(key)
        if folder is not None and not Path(folder).is_dir():
            raise UserError(f"{root / MODEL_JSON}: build.{key} folder {folder} does not exist")
    return model_pkg.build(
        cfg,
        seed=int(build.get("seed", 0)),
        pretrained_video=build.get("pretrained_video"),
        pretrained_vlm=build.get("pretrained_vlm"),
    )


def _load_weights(net, weights: Path) -> None:
    """The weights file into `net`, strictly: one line names a missing, extra or misshapen tensor."""
    from artifacts.checkpoint import read_safetensors

    state = read_safetensors(weights, "model weights")
    want = net.state_dict()
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    if missing or unexpected:
        kind, key = ("missing", missing[0]) if missing else ("unexpected", unexpected[0])
        raise UserError(f"{weights}: {kind} tensor {key} ({len(missing)} missing, {len(unexpected)} unexpected)")
    for key, value in state.items():
        if tuple(value.shape) != tuple(want[key].shape):
            raise UserError(
                f"{weights}: tensor {key} has shape {tuple(value.shape)}, the model wants {tuple(want[key].shape)}"
            )
    net.load_state_dict(state, strict=True)
