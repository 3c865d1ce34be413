import dataclasses

import pytest

from model import get_config, param_counts, with_variant
from model.configs import variant_name
from pipeline.errors import UserError


def test_data_shapes_per_config():
    tiny, small, paper = (get_config(n).data for n in ("tiny", "small", "paper"))
    assert tiny.latent_shape == (48, 3, 4, 8) and tiny.views == 1 and tiny.image_hw == (64, 128)
    assert small.latent_shape == (48, 3, 8, 16) and small.views == 3 and small.image_hw == (128, 256)
    assert paper.latent_shape == (48, 3, 44, 80)
    assert tiny.ego_dim == 4 * 3 + 8 and tiny.instruction_len == 64


def test_paper_param_counts():
    c = param_counts("paper")
    assert abs(c["cab"] - 16.8e6) <= 0.01 * 16.8e6
    assert abs(c["cif"] - 49.3e6) <= 0.02 * 49.3e6
    assert 4.9e9 <= c["video_backbone"] <= 5.1e9       # Wan2.2-TI2V-5B transformer
    assert 4.2e9 <= c["vlm_backbone"] <= 4.6e9         # Qwen3-VL-4B (text + vision)
    for key in ("decoder", "wam_action_expert", "vla_action_expert"):
        assert c[key] > 0
    assert c["total"] == sum(v for k, v in c.items() if k != "total")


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
