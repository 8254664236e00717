"""Qwen3-VL backbone with distinct learnable latent-action queries (tiny random model, no downloads)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration

from model.configs import VLMConfig, tiny_config
from model.tiny_tokenizer import QWEN3_VL_SPECIAL_TOKENS, build_tiny_tokenizer
from model.vlm import (
    LatentActionVLM,
    VLMInputBuilder,
    load_processing,
    preprocess_image,
    qwen3vl_config,
    token_ids,
)

Q = 6  # queries in these tests


@pytest.fixture(scope="module")
def parts():
    cfg = tiny_config().vlm
    tokenizer, image_processor = load_processing(cfg)
    ids = token_ids(tokenizer)
    torch.manual_seed(0)
    vlm = LatentActionVLM(cfg, Q, ids)
    builder = VLMInputBuilder(tokenizer, image_processor, cfg.image_size, Q)
    return cfg, vlm, builder


def views(batch: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 256, (batch, 40, 56, 3), dtype=torch.uint8, generator=g) for _ in range(2)]


def test_tiny_tokenizer_has_qwen_special_tokens_and_reloads(tmp_path):
    tokenizer = build_tiny_tokenizer()
    text = "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>put the bowl on the plate<|im_end|>"
    ids = tokenizer(text, add_special_tokens=False)["input_ids"]
    for token in QWEN3_VL_SPECIAL_TOKENS:  # each special token is one id, never split into bytes
        assert len(tokenizer(token, add_special_tokens=False)["input_ids"]) == 1
    assert tokenizer.decode(ids) == text
    tokenizer.save_pretrained(tmp_path)
    reloaded = AutoTokenizer.from_pretrained(tmp_path, local_files_only=True)
    assert reloaded(text, add_special_tokens=False)["input_ids"] == ids
    assert token_ids(reloaded) == token_ids(tokenizer)


def test_preprocess_image_resizes_uint8_hwc_to_chw():
    image = np.full((2, 30, 50, 3), 77, dtype=np.uint8)
    image[..., 1] = 200
    out = preprocess_image(image, 64)
    assert out.shape == (2, 3, 64, 64) and out.dtype == torch.uint8
    assert (out[:, 0] == 77).all() and (out[:, 1] == 200).all()  # constant channels stay constant
    same = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    assert torch.equal(preprocess_image(same, 64), same.permute(2, 0, 1))
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(np.zeros((8, 8, 3), dtype=np.float32), 64)


def test_prompt_layout_token_types_and_mrope_positions(parts):
    cfg, vlm, builder = parts
    inputs = builder(views(2), ["pick up the black bowl", "open"])
    ids = builder.ids
    per_image = builder.tokens_per_image
    assert per_image == (cfg.image_size // 32) ** 2
    assert torch.equal(inputs.mm_token_type_ids.bool(), inputs.input_ids == ids["image"])
    assert int(inputs.mm_token_type_ids[0].sum()) == 2 * per_image  # two views per sample
    assert inputs.image_grid_thw.tolist() == [[1, cfg.image_size // 16, cfg.image_size // 16]] * 4
    assert (inputs.mm_token_type_ids[:, -Q:] == 0).all()  # queries are text-type tokens at the end
    assert inputs.attention_mask[1, 0] == 0 and inputs.attention_mask[:, -Q:].all()  # left padding
    positions, _ = vlm.backbone.get_rope_index(
        inputs.input_ids,
        inputs.mm_token_type_ids,
        inputs.image_grid_thw,
        attention_mask=inputs.attention_mask,
    )  # [3, B, L]
    query_pos = positions[:, :, -Q:]
    assert (query_pos.diff(dim=-1) == 1).all()  # sequential text positions after the prompt
    assert (query_pos[0] == query_pos[1]).all() and (query_pos[1] == query_pos[2]).all()
    image_pos = positions[:, 0, inputs.input_ids[0] == ids["image"]][:, :per_image]  # first view's block
    side = cfg.image_size // 32
    assert image_pos[1].tolist() == [image_pos[1, 0].item() + i // side for i in range(per_image)]  # rows
    assert image_pos[2].tolist() == [image_pos[2, 0].item() + i % side for i in range(per_image)]  # cols


def test_left_padding_does_not_change_a_samples_latent_actions(parts):
    _, vlm, builder = parts
    images = views(2)
    with torch.no_grad():
        both = vlm(builder(images, ["put the cream cheese in the bowl", "go"]))
        alone = vlm(builder([v[1:] for v in images], ["go"]))
    assert both.shape == (2, Q, vlm.hidden_size)
    torch.testing.assert_close(both[1:], alone, atol=1e-4, rtol=1e-4)


def test_distinct_learnable_queries_get_distinct_gradients(parts):
    _, vlm, builder = parts
    queries = vlm.queries
    assert queries.shape == (Q, vlm.hidden_size) and queries.requires_grad
    assert torch.cdist(queries.detach(), queries.detach()).add(torch.eye(Q) * 1e9).min() > 1e-3
    vlm.zero_grad()
    out = vlm(builder(views(1), ["pick"]))  # [1, Q, H]
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(0))
    (out * weights).sum().backward()
    grad = queries.grad
    assert grad is not None and (grad.norm(dim=1) > 0).all()
    for i in range(Q):
        for j in range(i + 1, Q):
            assert not torch.allclose(grad[i], grad[j], atol=1e-6), (i, j)
    # each query is its own input: changing query j moves outputs j.. but not the earlier ones (causal LM)
    with torch.no_grad():
        base = vlm(builder(views(1), ["pick"]))
        queries[3] += 0.5
        moved = vlm(builder(views(1), ["pick"]))
        queries[3] -= 0.5
    torch.testing.assert_close(moved[:, :3], base[:, :3])
    assert (moved[:, 3] - base[:, 3]).abs().max() > 1e-3


def test_loads_a_local_pretrained_directory(tmp_path):
    """A Qwen3-VL-style dir (config + safetensors + tokenizer + preprocessor) loads by the real code path."""
    cfg = tiny_config().vlm
    tokenizer, image_processor = load_processing(cfg)
    torch.manual_seed(3)
    full = Qwen3VLForConditionalGeneration(qwen3vl_config(cfg, token_ids(tokenizer)))
    full.save_pretrained(tmp_path)
    tokenizer.save_pretrained(tmp_path)
    image_processor.save_pretrained(tmp_path)
    assert any(p.suffix == ".safetensors" for p in tmp_path.iterdir())
    local = VLMConfig(**{**cfg.__dict__, "pretrained_path": str(tmp_path)})
    tok2, proc2 = load_processing(local)
    assert token_ids(tok2) == token_ids(tokenizer) and proc2.patch_size == image_processor.patch_size
    vlm = LatentActionVLM(local, Q, token_ids(tok2))
    saved = full.model.state_dict()
    loaded = vlm.backbone.state_dict()
    assert saved.keys() == loaded.keys()
    for key in saved:
        torch.testing.assert_close(loaded[key], saved[key], atol=0, rtol=0, msg=key)


def stock_forward(vlm, inputs):
    """The query states as transformers' Qwen3-VL computes them by itself: image features scattered by a
    boolean mask, M-RoPE positions and the padding mask derived inside from the 2-D attention mask, DeepStack by
    a boolean index (the class's own _deepstack_process) — the reference of LatentActionVLM.forward."""
    backbone = vlm.backbone
    input_ids = inputs.input_ids
    batch_size, length = input_ids.shape
    embeds = backbone.get_input_embeddings()(input_ids)
    vision = backbone.get_image_features(inputs.pixel_values, inputs.image_grid_thw, return_dict=True)
    image_mask = input_ids == vlm.image_token_id
    embeds = embeds.masked_scatter(image_mask[..., None], torch.cat(vision.pooler_output, 0))
    queries = vlm.queries[None].expand(batch_size, -1, -1)
    embeds = torch.cat([embeds[:, : length - Q], queries], 1)
    position_ids, _ = backbone.get_rope_index(
        input_ids, inputs.mm_token_type_ids, inputs.image_grid_thw, attention_mask=inputs.attention_mask
    )
    out = backbone.language_model(
        inputs_embeds=embeds,
        attention_mask=inputs.attention_mask,
        position_ids=position_ids,
        visual_pos_masks=image_mask,
        deepstack_visual_embeds=vision.deepstack_features,
        use_cache=False,
    )
    return out.last_hidden_state[:, length - Q :]


@pytest.mark.parametrize("tasks", [["put the cream cheese in the bowl", "go"], ["open it", "open it"]])
def test_host_side_inputs_give_transformers_own_result(parts, tasks, monkeypatch):
    """Positions and mask precomputed on the host, image features and DeepStack by index: the query states
    and the gradients equal transformers' own path bitwise, with left padding (a 4-D mask) and without (None)."""
    _, vlm, builder = parts
    inputs = builder(views(2, seed=4), tasks)
    _, mask = vlm.host_inputs(inputs)
    assert (mask is None) == (tasks[0] == tasks[1])
    vlm.zero_grad()
    ours = vlm(inputs)
    ours.square().sum().backward()
    ours_grads = {n: p.grad.clone() for n, p in vlm.named_parameters() if p.grad is not None}
    monkeypatch.delattr(vlm.backbone.language_model, "_deepstack_process")  # the class's own
    vlm.zero_grad()
    theirs = stock_forward(vlm, inputs)
    theirs.square().sum().backward()
    assert torch.equal(ours, theirs), (ours - theirs).abs().max()
    theirs_grads = {n: p.grad for n, p in vlm.named_parameters() if p.grad is not None}
    assert ours_grads.keys() == theirs_grads.keys()
    for name, grad in ours_grads.items():
        assert torch.equal(grad, theirs_grads[name]), name


def test_the_forward_reads_nothing_back_from_the_device(parts, monkeypatch):
    """On the meta device every host read of a device tensor raises (item, tolist, a boolean index's
    nonzero): the VLM's forward and backward run there, with the prompt's tensors on the host; transformers'
    own path does not."""
    import copy

    _, vlm, builder = parts
    meta = copy.deepcopy(vlm).to("meta")
    inputs = builder(views(2, seed=5), ["put the cream cheese in the bowl", "go"])
    moved = inputs.to("meta")
    assert moved.image_grid_thw.device.type == "cpu" and moved.pixel_values.device.type == "meta"
    out = meta(inputs)
    assert out.device.type == "meta" and out.shape == (2, Q, meta.hidden_size)
    out.sum().backward()
    assert meta.queries.grad is not None
    monkeypatch.delattr(meta.backbone.language_model, "_deepstack_process")
    with pytest.raises((RuntimeError, NotImplementedError)):
        stock_forward(meta, moved)
