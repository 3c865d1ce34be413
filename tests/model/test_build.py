"""build(): seeding, and loading real weights from local folders with from_pretrained."""

import json

import pytest
import torch

from base.errors import UserError
from model import build, get_config
from model.backbones import build_video_backbone, build_vlm_backbone


def test_build_is_deterministic_and_leaves_global_rng(tiny_cfg):
    state = torch.random.get_rng_state()
    a = build("tiny", seed=3).state_dict()
    assert torch.equal(torch.random.get_rng_state(), state)
    b = build("tiny", seed=3).state_dict()
    c = build("tiny", seed=4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_pretrained_backbones_load_unchanged(tmp_path, tiny_cfg, tiny_batch):
    from transformers import Qwen3VLForConditionalGeneration

    torch.manual_seed(123)
    dit = build_video_backbone(tiny_cfg.video)
    dit.save_pretrained(tmp_path / "wan" / "transformer")
    vlm = Qwen3VLForConditionalGeneration(tiny_cfg.vlm.hf_config())
    vlm.save_pretrained(tmp_path / "qwen")
    model = build("tiny", pretrained_video=tmp_path / "wan", pretrained_vlm=tmp_path / "qwen", seed=0)
    ref_v = dit.state_dict()
    assert all(torch.equal(v, ref_v[k]) for k, v in model.video.dit.state_dict().items())
    ref_q = vlm.model.state_dict()
    got_q = model.vlm.vlm.state_dict()
    assert set(got_q) == set(ref_q)
    assert all(torch.equal(v, ref_q[k]) for k, v in got_q.items())
    out = model.plan(tiny_batch)
    assert torch.isfinite(out["trajectory"]).all()


def test_pretrained_errors_are_user_errors(tmp_path, tiny_cfg):
    with pytest.raises(UserError, match="no config.json"):
        build_video_backbone(tiny_cfg.video, tmp_path / "missing")
    small = get_config("small")
    torch.manual_seed(0)
    build_video_backbone(small.video).save_pretrained(tmp_path / "wan_small")
    with pytest.raises(UserError, match="num_attention_heads|attention_head_dim|num_layers"):
        build_video_backbone(tiny_cfg.video, tmp_path / "wan_small")
    (tmp_path / "q").mkdir()
    (tmp_path / "q" / "config.json").write_text(json.dumps({"model_type": "qwen3_vl"}))
    with pytest.raises(UserError, match="text_config"):
        build_vlm_backbone(tiny_cfg.vlm, tmp_path / "q")


def test_byte_tokenizer_for_random_configs(tiny_model, tiny_batch):
    ids, valid = tiny_model.vlm.tokenizer(tiny_batch["instruction"])
    n = (tiny_batch["instruction"] != 0).sum(1)
    assert valid.sum(1).tolist() == n.tolist()
    assert ids[0, 0].item() == tiny_batch["instruction"][0, 0].item() + get_config("tiny").vlm.byte_token_offset
    assert (ids[~valid] == get_config("tiny").vlm.pad_token_id).all()


def test_pretrained_vlm_without_weights_is_user_error(tmp_path, tiny_cfg):
    tiny_cfg.vlm.hf_config().save_pretrained(tmp_path / "q2")
    with pytest.raises(UserError, match="pretrained VLM"):
        build_vlm_backbone(tiny_cfg.vlm, tmp_path / "q2")


def test_tokenizer_from_pretrained_folder(tmp_path, tiny_cfg, tiny_batch):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen3VLForConditionalGeneration

    words = sorted(
        {
            w
            for text in (
                "turn left at the next intersection",
                "go straight and keep the lane",
                "turn right after the crosswalk",
                "follow the road and stop at the red light",
                "change to the left lane and continue",
                "slow down and yield to the pedestrian",
            )
            for w in text.split()
        }
    )
    vocab = {"[UNK]": 7, **{w: 20 + i for i, w in enumerate(words)}}
    tk = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(tiny_cfg.vlm.hf_config()).save_pretrained(tmp_path / "qwen")
    PreTrainedTokenizerFast(tokenizer_object=tk, unk_token="[UNK]").save_pretrained(tmp_path / "qwen")
    model = build("tiny", pretrained_vlm=tmp_path / "qwen", seed=0)
    ids, valid = model.vlm.tokenizer(tiny_batch["instruction"])
    text = bytes(b for b in tiny_batch["instruction"][0].tolist() if b).decode()
    assert ids[0, : len(text.split())].tolist() == [vocab[w] for w in text.split()]
    assert valid[0].sum().item() == len(text.split())
    assert torch.isfinite(model.loss_vla(tiny_batch)["loss"])


def test_truncated_pretrained_video_weights_are_a_user_error(tmp_path, tiny_cfg):
    build_video_backbone(tiny_cfg.video).save_pretrained(tmp_path / "wan")
    weights = next((tmp_path / "wan").glob("*.safetensors"))
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(UserError, match="pretrained video backbone .* cannot load weights"):
        build_video_backbone(tiny_cfg.video, tmp_path / "wan")
