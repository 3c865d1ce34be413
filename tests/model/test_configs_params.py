import dataclasses

import pytest

from base.errors import UserError
from base.sample import CONFIG_NAMES, SAMPLES
from model import get_config, param_counts, with_variant
from model.brainwam import vla_geometry, wam_geometry
from model.configs import CONFIGS, LEGACY_FIELDS, variant_name, with_legacy_fields
from model.expert import ExpertGeometry


def linear(n_in: int, n_out: int, bias: bool = True) -> int:
    return n_in * n_out + (n_out if bias else 0)


def time_mlp(freq: int, w: int) -> int:
    return linear(freq, w) + linear(w, w)


def expert_count(g: ExpertGeometry) -> int:
    """An action expert's parameters from its geometry (model/expert.py, term by term)."""
    w, hd = g.width, g.head_dim
    qn, kn = (g.q_heads * hd, g.kv_heads * hd) if g.qk_norm == "across" else (hd, hd)
    layer = (
        linear(w, g.q_heads * hd, g.bias)
        + 2 * linear(w, g.kv_heads * hd, g.bias)
        + linear(g.q_heads * hd, w, g.bias)
        + qn
        + kn
        + linear(w, g.ffn_dim)
        + linear(g.ffn_dim, w)
        + 6 * w
    )
    ego = linear(g.ego_dim, w) if g.ego_token else 0
    return (
        linear(g.pose_dim, w)
        + ego
        + (int(g.ego_token) + g.horizon) * w
        + time_mlp(g.freq_dim, w)
        + linear(w, 6 * w)
        + g.depth * layer
        + 2 * w
        + linear(w, g.pose_dim)
    )


def cif_count(cfg) -> int:
    """CIF with the paper's time embedding (cif_time="linear"): sinusoid of width D, one Linear."""
    d, w, f = cfg.fusion_dim, cfg.expert.width, cfg.fusion_ffn
    layer = linear(d, 6 * d) + linear(d, 3 * d) + linear(d, d) + 3 * d * f
    return 2 * linear(w, d) + 2 * d + linear(d, d) + cfg.fusion_layers * layer


def cab_count(cfg) -> int:
    w, inner = cfg.expert.width, cfg.cab_heads * cfg.cab_head_dim
    cross = 2 * (2 * w) + 3 * w * inner + inner * w  # two affine LayerNorms, q/k/v/o without bias
    return len(cfg.cab_layers) * (2 * cross + 2 * w)  # both directions and their gates


def decoder_count(cfg) -> int:
    d = cfg.fusion_dim
    return time_mlp(cfg.expert.freq_dim, d) + linear(d, 2 * d) + linear(d, d) + linear(d, cfg.data.pose_dim)


def test_the_config_names_every_choice_offers_are_the_configs_and_their_samples():
    assert tuple(CONFIGS) == CONFIG_NAMES
    assert all(get_config(name).data is SAMPLES[name] for name in CONFIG_NAMES)


def test_data_shapes_per_config():
    tiny, small, paper = (get_config(n).data for n in ("tiny", "small", "paper"))
    assert tiny.latent_shape == (48, 3, 4, 8) and tiny.views == ("front",) and tiny.image_hw == (64, 128)
    assert small.latent_shape == (48, 3, 8, 16) and small.num_views == 3 and small.image_hw == (128, 256)
    assert paper.latent_shape == (48, 3, 44, 80) and paper.num_views == 3 and paper.image_hw == (448, 800)
    assert tiny.ego_dim == 4 * 3 + 8 and tiny.instruction_len == 64


def test_paper_param_counts():
    cfg = get_config("paper")
    c = param_counts("paper")
    # the paper's figures as it rounds them: CIF 49.3M, CAB 16.8M (docs/model.md: the CIF layout)
    assert c["cif"] == cif_count(cfg) == 49_308_672 and f"{c['cif'] / 1e6:.1f}M" == "49.3M"
    assert c["cab"] == cab_count(cfg) == 16_797_696 and f"{c['cab'] / 1e6:.1f}M" == "16.8M"
    assert c["decoder"] == decoder_count(cfg) == 4_464_643
    # the WAM expert has no ego token by default (the paper's Eq. 7), the VLA expert has one
    assert c["wam_action_expert"] == expert_count(wam_geometry(cfg)) == 637_602_819
    assert c["vla_action_expert"] == expert_count(vla_geometry(cfg)) == 687_542_275
    assert 4.9e9 <= c["video_backbone"] <= 5.1e9  # Wan2.2-TI2V-5B transformer
    assert 4.2e9 <= c["vlm_backbone"] <= 4.6e9  # Qwen3-VL-4B (text + vision)
    assert c["total"] == sum(v for k, v in c.items() if k != "total")


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_embedded_config_param_counts_follow_the_formulas(name):
    cfg = get_config(name)
    c = param_counts(name)
    assert c["cif"] == cif_count(cfg) and c["cab"] == cab_count(cfg) and c["decoder"] == decoder_count(cfg)
    assert c["wam_action_expert"] == expert_count(wam_geometry(cfg))
    assert c["vla_action_expert"] == expert_count(vla_geometry(cfg))
    t = param_counts(name, "tri-mot")
    assert t["trimot_action_expert"] == expert_count(wam_geometry(cfg, ego_token=True))


def test_ego_token_placement():
    paper = get_config("paper")
    assert paper.ego_token == "vla" and all(get_config(n).ego_token == "vla" for n in ("tiny", "small"))
    both = dataclasses.replace(paper, ego_token="both")
    assert not wam_geometry(paper).ego_token and wam_geometry(both).ego_token and vla_geometry(paper).ego_token
    c, cb = param_counts(paper), param_counts(both)
    w, ego = paper.expert.width, paper.data.ego_dim
    assert cb["wam_action_expert"] - c["wam_action_expert"] == ego * w + w + w  # ego_in and its position
    assert cb["vla_action_expert"] == c["vla_action_expert"]
    with pytest.raises(UserError, match="ego_token"):
        dataclasses.replace(paper, ego_token="wam")


def test_legacy_model_config_fills_what_older_artifacts_were_trained_with():
    """A model_config recorded before ego_token / cif_time / ego_norm / flow.video_shift: E
    in both experts, the 2-layer-MLP CIF time embedding, raw ego inputs, no video shift
    (the counts of that time)."""
    from model.persist import _plain, config_from_dict

    cfg = get_config("paper")
    old = _plain(cfg)
    for key in ("ego_token", "cif_time", "action_norm", "ego_norm", "action_origin"):
        del old[key]
    del old["flow"]["video_shift"]
    back = config_from_dict(with_legacy_fields(old), type(cfg), "model_config")
    assert (
        back.ego_token,
        back.cif_time,
        back.action_norm,
        back.ego_norm,
        back.action_origin,
        back.flow.video_shift,
    ) == ("both", "mlp", "global", "none", "velocity", 1.0)
    assert set(LEGACY_FIELDS) == {"action_norm", "ego_token", "cif_time", "ego_norm", "action_origin"}
    c = param_counts(back)
    assert (c["cif"], c["wam_action_expert"]) == (49_571_840, 637_625_347)
    # a config that records its fields keeps them
    assert config_from_dict(with_legacy_fields(_plain(cfg)), type(cfg), "model_config") == cfg


def test_variant_rows_switch_modules():
    assert param_counts("tiny", "cif-only")["cab"] == 0
    c = param_counts("tiny", "cab-only")
    assert c["cif"] == 0 and c["cab"] > 0
    w = param_counts("tiny", "wam-only")
    assert w["vlm_backbone"] == 0 and w["vla_action_expert"] == 0 and w["cab"] == 0
    t = param_counts("tiny", "tri-mot")
    assert t["trimot_action_expert"] > 0 and t["wam_action_expert"] == 0 and t["vla_action_expert"] == 0
    assert variant_name(with_variant(get_config("tiny"), "cab-only")) == "cab-only"
    assert variant_name(with_variant(get_config("tiny"), "cif-only")) == "cif-only"


def test_bad_config_values_are_user_errors():
    with pytest.raises(UserError, match="unknown"):
        get_config("huge")
    with pytest.raises(UserError, match="variant"):
        with_variant(get_config("tiny"), "quad-mot")
    with pytest.raises(UserError, match="cab_layers"):
        dataclasses.replace(get_config("tiny"), cab_layers=(5,))
    with pytest.raises(UserError, match="fusion"):
        dataclasses.replace(get_config("tiny"), fusion="concat")
    with pytest.raises(UserError, match="mask"):
        dataclasses.replace(get_config("tiny"), mask="causal")
    with pytest.raises(UserError, match="cif_time"):
        dataclasses.replace(get_config("tiny"), cif_time="none")
    with pytest.raises(UserError, match="video_shift"):
        tiny = get_config("tiny")
        dataclasses.replace(tiny, flow=dataclasses.replace(tiny.flow, video_shift=0.0))


def test_the_paper_sample_sizes_follow_the_patch_rules():
    """Frames: whole DiT tokens (VAE stride 16 x patch 2 = 32 px).  VLM views: whole merged
    Qwen3-VL patches (16 px x 2 x 2 = 32 px) at a NAVSIM camera's 16:9, the size Qwen3-VL's
    own processor gives a 1920 x 1080 frame at 350 tokens, and one it leaves as it is."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize

    cfg = get_config("paper")
    d = cfg.data
    assert (d.frame_hw, d.image_hw, d.views) == ((704, 1280), (448, 800), ("front", "left", "right"))
    token = 16 * cfg.video.patch_size[1]
    merged = cfg.vlm.patch_size * cfg.vlm.spatial_merge_size
    assert (token, merged) == (32, 32)
    assert (d.frame_hw[0] // token, d.frame_hw[1] // token) == (22, 40)  # DiT tokens per latent frame
    assert (d.image_hw[0] // merged, d.image_hw[1] // merged) == (14, 25)  # 350 VLM tokens per view
    assert smart_resize(1080, 1920, factor=merged, max_pixels=360_000) == d.image_hw
    assert smart_resize(*d.image_hw, factor=merged, min_pixels=65_536, max_pixels=16_777_216) == d.image_hw
    assert abs((d.image_hw[1] / d.image_hw[0]) / (1920 / 1080) - 1) < 0.005  # the camera's aspect, within 0.5 %


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(image_hw=(432, 800)), "image size 432x800 is not a multiple of 32"),
        (dict(frame_hw=(704, 1264)), r"frame size 704x1264 is not a multiple of 32x32"),
        (dict(text_dim=2048), "data.text_dim 2048 is not the DiT's text_dim 4096"),
    ],
)
def test_a_sample_that_does_not_fit_the_networks_is_refused(change, message):
    cfg = get_config("paper")
    with pytest.raises(UserError, match=message):
        dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **change))


def test_a_recorded_data_shape_is_rebuilt_as_its_sample_contract():
    """model.json written before base/sample.py recorded DataShape: a view count and
    NAVSIM's fixed sizes as fields."""
    from model.persist import _plain, config_from_dict

    cfg = get_config("tiny")
    old = _plain(cfg)
    old["data"] = {
        "frame_hw": [64, 128],
        "future_frames": 8,
        "views": 1,
        "image_hw": [64, 128],
        "instruction_len": 64,
        "text_len": 64,
        "history": 4,
        "status_dim": 8,
        "waypoints": 8,
        "waypoint_interval_s": 0.5,
        "pose_dim": 3,
        "latent_channels": 48,
    }
    assert config_from_dict(with_legacy_fields(old), type(cfg), "model_config") == cfg
    old["data"]["waypoints"] = 6
    with pytest.raises(UserError, match=r"model_config.data.waypoints: recorded 6, the sample contract fixes 8"):
        with_legacy_fields(old)
