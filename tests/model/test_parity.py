"""Our Dual-MoT forward of the backbone tokens reproduces the reference libraries."""

import copy

import torch

from model.backbones import build_video_backbone, build_vlm_backbone
from model.configs import get_config
from model.counters import LayerCounter
from model.expert import ExpertGeometry
from model.qwen_branch import MatmulPatchProjection, QwenBranch, QwenRun, patchify
from model.tokenizer import ByteTokenizer
from model.wan_branch import WanBranch, WanRun


def _geometry(width, depth, q, kv, hd, norm, bias):
    return ExpertGeometry(
        width=width,
        depth=depth,
        ffn_dim=2 * width,
        q_heads=q,
        kv_heads=kv,
        head_dim=hd,
        qk_norm=norm,
        bias=bias,
        horizon=8,
        pose_dim=3,
        ego_dim=20,
        freq_dim=32,
    )


def test_wan_backbone_parity_with_diffusers():
    cfg = get_config("tiny")
    torch.manual_seed(0)
    dit = build_video_backbone(cfg.video).eval()
    branch = WanBranch(dit, _geometry(32, 2, 2, 2, 16, "across", True), cfg.video.text_dim, LayerCounter())
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 48, 3, 4, 8, generator=g)
    n = 3 * 2 * 4
    t = torch.full((2, n), 700.0)
    t[:, : 2 * 4] = 0.0  # clean first latent frame, as TI2V
    t[1] = t[1] * 0.5
    text = torch.randn(2, 16, cfg.video.text_dim, generator=g)
    with torch.no_grad():
        ref = dit(x, t, text, return_dict=False)[0]
        run = WanRun(branch, branch.video_tokens(x, t, text), None, None)
        for i in range(run.depth):
            run.layer(i)
        ours = run.video_velocity()
    assert ours.shape == ref.shape
    assert (ours - ref).abs().max().item() <= 1e-5


def _qwen_inputs(cfg, views=1):
    g = torch.Generator().manual_seed(3)
    images = torch.randint(0, 256, (1, views, 3, 64, 128), generator=g, dtype=torch.uint8)
    instruction = torch.zeros(1, 64, dtype=torch.uint8)
    text = b"turn left at the next intersection"
    instruction[0, : len(text)] = torch.tensor(list(text), dtype=torch.uint8)
    return images, instruction, text


def test_qwen_backbone_parity_with_transformers():
    cfg = get_config("tiny")
    torch.manual_seed(0)
    vlm = build_vlm_backbone(cfg.vlm).eval()
    reference = copy.deepcopy(vlm)  # transformers' own modules: the branch swaps the patch embedding
    v = cfg.vlm
    tok = ByteTokenizer(v.byte_token_offset, v.pad_token_id, len(b"turn left at the next intersection"))
    branch = QwenBranch(
        vlm, _geometry(32, 2, 4, 2, 16, "per_head", False), tok, v.image_mean, v.image_std, LayerCounter()
    )
    for views in (1, 2):
        images, instruction, text = _qwen_inputs(cfg, views)
        pixels, grid = patchify(images[0], 16, 2, 2, v.image_mean, v.image_std)
        n_img = (64 // 32) * (128 // 32)
        ids = []
        types = []
        for _ in range(views):
            ids += [v.vision_start_token_id] + [v.image_token_id] * n_img + [v.vision_end_token_id]
            types += [0] + [1] * n_img + [0]
        text_ids = [b + v.byte_token_offset for b in text]
        ids += text_ids
        types += [0] * len(text_ids)
        with torch.no_grad():
            ref = reference(
                input_ids=torch.tensor([ids]),
                pixel_values=pixels,
                image_grid_thw=grid,
                mm_token_type_ids=torch.tensor([types]),
            ).last_hidden_state
            prefix = branch.prefix_inputs(images, instruction)
            run = QwenRun(branch, prefix, None, None)
            for i in range(run.depth):
                run.layer(i)
            ours = run.prefix_hidden()
        assert ours.shape == ref.shape
        assert (ours - ref).abs().max().item() <= 1e-5


def test_matmul_patch_embedding_matches_the_convolution():
    from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionPatchEmbed

    cfg = get_config("small").vlm.hf_config().vision_config
    torch.manual_seed(0)
    conv = Qwen3VLVisionPatchEmbed(cfg)
    ours = copy.deepcopy(conv)
    ours.proj = MatmulPatchProjection(ours.proj)
    assert ours.state_dict().keys() == conv.state_dict().keys()
    assert {k: v.shape for k, v in ours.state_dict().items()} == {k: v.shape for k, v in conv.state_dict().items()}
    images = torch.randint(0, 256, (4, 3, 64, 128), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    pixels, _ = patchify(
        images, cfg.patch_size, cfg.spatial_merge_size, cfg.temporal_patch_size, (0.5,) * 3, (0.5,) * 3
    )
    ref_out, our_out = conv(pixels), ours(pixels)
    assert our_out.shape == ref_out.shape == (pixels.shape[0], cfg.hidden_size)
    assert (our_out - ref_out).abs().max().item() <= 1e-5
    assert not torch.equal(our_out, ref_out)  # another summation order: the test sees the swap
    upstream = torch.randn(ref_out.shape, generator=torch.Generator().manual_seed(2))
    (ref_out * upstream).sum().backward()
    (our_out * upstream).sum().backward()
    for name, p in conv.named_parameters():
        q = dict(ours.named_parameters())[name]
        scale = p.grad.abs().max().item()
        assert (q.grad - p.grad).abs().max().item() <= 1e-6 * scale, name  # fp32 sums over 3072 patches


def test_patchify_matches_qwen_image_processor():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    cfg = get_config("tiny").vlm
    images = torch.randint(0, 256, (2, 3, 64, 128), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    proc = Qwen2VLImageProcessorPil(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        image_mean=list(cfg.image_mean),
        image_std=list(cfg.image_std),
        do_resize=False,
    )
    ref = proc(images=[im.permute(1, 2, 0).numpy() for im in images], return_tensors="pt")
    ours, grid = patchify(images, 16, 2, 2, cfg.image_mean, cfg.image_std)
    assert torch.equal(grid, ref["image_grid_thw"])
    assert (ours - ref["pixel_values"]).abs().max().item() <= 1e-5
