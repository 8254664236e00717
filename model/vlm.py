"""Qwen3-VL backbone with T*K distinct learnable latent-action queries (plus optional embodied queries).

Prompt of one sample (left-padded to the batch's longest prompt, so the queries sit at the last Q
positions of every row):

    <|im_start|>user\\n [<|vision_start|> <|image_pad|>*n <|vision_end|>] per view, task <|im_end|>\\n
    <|im_start|>assistant\\n  q_1 ... q_Q

The query positions hold a placeholder id (the pad token) in `input_ids` (text type 0 in
`mm_token_type_ids`, so M-RoPE gives them sequential text positions after the prompt); their input
embeddings are replaced by the learnable `queries` parameter [Q, H], one distinct vector per query. The
decoder's last hidden states at those positions are returned; no vocabulary logits are computed.

`preprocess_image` is the one image resize used by training and by sim_eval.

No host sync in the forward (a GPU keeps running ahead of the host): everything that transformers' Qwen3-VL
would read back from the device is computed on the host from the prompt the builder made, before the copy —
the M-RoPE position ids (Qwen3VLModel.get_rope_index) and the text attention mask (transformers'
create_causal_mask: None without padding, else the 4D mask it would build) — and passed precomputed;
`image_grid_thw` never leaves the host (the vision tower reads it with `tolist()`); the image features go into
their prompt slots, and the DeepStack features onto them, by index (`image_index`, known on the host) instead of
a boolean mask, whose indexing is a `nonzero` (a sync). What transformers still does on CUDA is listed in
docs/training.md ("Host syncs").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import AutoImageProcessor, AutoTokenizer, Qwen3VLConfig, Qwen3VLModel
from transformers.masking_utils import create_causal_mask
from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
from transformers.utils.generic import is_flash_attention_requested

from model.configs import VLMConfig
from model.tiny_tokenizer import build_tiny_tokenizer

IMAGE_TOKEN = "<|image_pad|>"
VIDEO_TOKEN = "<|video_pad|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
QWEN_IMAGE_MEAN_STD = (0.5, 0.5, 0.5)  # Qwen3-VL's preprocessor_config.json image_mean / image_std


def preprocess_image(image: torch.Tensor | np.ndarray, size: int) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> uint8 [..., 3, size, size] (bilinear, antialiased; aspect not preserved)."""
    image = torch.as_tensor(image)
    if image.dtype != torch.uint8 or image.shape[-1] != 3:
        raise ValueError(
            f"preprocess_image: expected uint8 [..., H, W, 3], got {image.dtype} {tuple(image.shape)}"
        )
    *lead, height, width, _ = image.shape
    chw = image.reshape(-1, height, width, 3).permute(0, 3, 1, 2).float()  # [N, 3, H, W]
    if (height, width) != (size, size):
        chw = F.interpolate(chw, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    out = chw.round().clamp(0, 255).to(torch.uint8)  # [N, 3, size, size]
    return out.reshape(*lead, 3, size, size)


def load_processing(cfg: VLMConfig):
    """(tokenizer, image_processor) from the local pretrained/processor dir, or the tiny test tokenizer."""
    path = cfg.pretrained_path or cfg.processor_path
    tokenizer: Any
    if path is None:
        tokenizer = build_tiny_tokenizer()
        image_processor = Qwen2VLImageProcessor(
            patch_size=cfg.vision_patch_size,
            merge_size=cfg.vision_merge_size,
            temporal_patch_size=2,
            image_mean=list(QWEN_IMAGE_MEAN_STD),
            image_std=list(QWEN_IMAGE_MEAN_STD),
        )
        return tokenizer, image_processor
    tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    image_processor = AutoImageProcessor.from_pretrained(path, local_files_only=True)
    return tokenizer, image_processor


def token_ids(tokenizer) -> dict[str, int]:
    """Ids of the multimodal special tokens; raises if the tokenizer lacks one."""
    ids = {}
    for name, token in (
        ("image", IMAGE_TOKEN),
        ("video", VIDEO_TOKEN),
        ("start", VISION_START),
        ("end", VISION_END),
    ):
        index = tokenizer.convert_tokens_to_ids(token)
        if index is None or index == tokenizer.unk_token_id:
            raise ValueError(f"tokenizer {type(tokenizer).__name__} has no special token {token!r}")
        ids[name] = int(index)
    if tokenizer.pad_token_id is None:
        raise ValueError(
            f"tokenizer {type(tokenizer).__name__} has no pad token (used as the query placeholder)"
        )
    ids["pad"] = int(tokenizer.pad_token_id)
    return ids


def qwen3vl_config(cfg: VLMConfig, ids: dict[str, int]) -> Qwen3VLConfig:
    """A transformers Qwen3VLConfig for random init from the VLMConfig sizes."""
    text = {
        "vocab_size": cfg.vocab_size,
        "hidden_size": cfg.text_hidden_size,
        "intermediate_size": cfg.text_intermediate_size,
        "num_hidden_layers": cfg.text_layers,
        "num_attention_heads": cfg.text_heads,
        "num_key_value_heads": cfg.text_kv_heads,
        "head_dim": cfg.text_head_dim,
        "max_position_embeddings": 262144,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": cfg.rope_theta,
            "mrope_section": list(cfg.mrope_section),
            "mrope_interleaved": True,
        },
        "tie_word_embeddings": True,
        "pad_token_id": ids["pad"],
    }
    vision = {
        "depth": cfg.vision_depth,
        "hidden_size": cfg.vision_hidden_size,
        "intermediate_size": cfg.vision_intermediate_size,
        "num_heads": cfg.vision_heads,
        "out_hidden_size": cfg.text_hidden_size,
        "patch_size": cfg.vision_patch_size,
        "spatial_merge_size": cfg.vision_merge_size,
        "temporal_patch_size": 2,
        "num_position_embeddings": cfg.vision_num_position_embeddings,
        "deepstack_visual_indexes": list(cfg.deepstack_indexes),
    }
    return Qwen3VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=ids["image"],
        video_token_id=ids["video"],
        vision_start_token_id=ids["start"],
        vision_end_token_id=ids["end"],
        tie_word_embeddings=True,
    )


@dataclass
class VLMInputs:
    """Tensors of one VLM call (see module docstring for the layout), as the builder makes them on the host."""

    input_ids: torch.Tensor  # long [B, L]
    attention_mask: torch.Tensor  # long [B, L], 0 on left padding
    mm_token_type_ids: torch.Tensor  # int [B, L], 1 on image tokens
    pixel_values: torch.Tensor  # float [sum_i h_i*w_i, 3*2*patch*patch]
    image_grid_thw: torch.Tensor  # long [B*V, 3]; stays on the host (`to` leaves it)
    image_index: torch.Tensor  # long [N_img], flat positions b * L + j of the image tokens, ascending

    def to(self, device: torch.device | str) -> VLMInputs:
        """On `device` without blocking the host, but `image_grid_thw` (host metadata of the vision tower)."""
        moved = {k: getattr(self, k).to(device, non_blocking=True) for k in self.__dataclass_fields__}
        return VLMInputs(**{**moved, "image_grid_thw": self.image_grid_thw})


class VLMInputBuilder:
    """Builds VLMInputs from per-view uint8 images and instructions (the same code at train and eval)."""

    def __init__(self, tokenizer, image_processor, image_size: int, num_queries: int) -> None:
        self.tokenizer = tokenizer
        self.image_processor = image_processor
        self.image_size = image_size
        self.num_queries = num_queries
        self.ids = token_ids(tokenizer)
        merge = int(image_processor.merge_size)
        patch = int(image_processor.patch_size)
        if image_size % (patch * merge):
            raise ValueError(f"image_size={image_size} not a multiple of the image processor's patch*merge")
        self.tokens_per_image = (image_size // patch // merge) ** 2

    def prompt(self, task: str, num_views: int) -> str:
        image = VISION_START + IMAGE_TOKEN * self.tokens_per_image + VISION_END
        return f"<|im_start|>user\n{image * num_views}{task}<|im_end|>\n<|im_start|>assistant\n"

    def __call__(self, views: Sequence[torch.Tensor], tasks: Sequence[str]) -> VLMInputs:
        """views: V tensors uint8 [B, H, W, 3]; tasks: B strings."""
        batch_size, num_views = len(tasks), len(views)
        if any(v.shape[0] != batch_size for v in views):
            raise ValueError(f"views have batch sizes {[v.shape[0] for v in views]} but {batch_size} tasks")
        images = torch.stack([preprocess_image(v, self.image_size) for v in views], 1)  # [B, V, 3, S, S]
        flat = list(images.flatten(0, 1))  # B*V tensors [3, S, S], sample-major then view
        pixels = self.image_processor(images=flat, do_resize=False, return_tensors="pt")
        rows = [
            self.tokenizer(self.prompt(t, num_views), add_special_tokens=False)["input_ids"] for t in tasks
        ]
        rows = [r + [self.ids["pad"]] * self.num_queries for r in rows]  # query placeholders at the end
        length = max(len(r) for r in rows)
        input_ids = torch.full((batch_size, length), self.ids["pad"], dtype=torch.long)  # [B, L]
        attention_mask = torch.zeros((batch_size, length), dtype=torch.long)  # [B, L]
        for b, row in enumerate(rows):  # left padding
            input_ids[b, length - len(row) :] = torch.tensor(row)
            attention_mask[b, length - len(row) :] = 1
        mm_token_type_ids = (input_ids == self.ids["image"]).to(torch.int32)  # [B, L]
        image_index = [  # from the Python rows: no tensor is read
            b * length + length - len(row) + j
            for b, row in enumerate(rows)
            for j, token in enumerate(row)
            if token == self.ids["image"]
        ]
        return VLMInputs(
            input_ids=input_ids,
            attention_mask=attention_mask,
            mm_token_type_ids=mm_token_type_ids,
            pixel_values=pixels["pixel_values"],
            image_grid_thw=pixels["image_grid_thw"],
            image_index=torch.tensor(image_index, dtype=torch.long),
        )


def deepstack_by_index(
    hidden_states: torch.Tensor, visual_pos_masks: torch.Tensor, visual_embeds: torch.Tensor
) -> torch.Tensor:
    """transformers' Qwen3VLTextModel._deepstack_process (hidden[mask] += visual_embeds, on a copy) with the
    image positions given as flat indices into [B * L] (`VLMInputs.image_index`) instead of a boolean mask:
    the same values, without the `nonzero` a boolean index runs (a device sync on CUDA)."""
    flat = hidden_states.reshape(-1, hidden_states.shape[-1])  # [B*L, H]
    summed = flat.index_select(0, visual_pos_masks) + visual_embeds.to(flat.dtype)  # [N_img, H]
    return flat.index_put((visual_pos_masks,), summed).view_as(hidden_states)


class LatentActionVLM(nn.Module):
    """Qwen3VLModel + Q distinct learnable query embeddings; returns their last hidden states [B, Q, H]."""

    def __init__(self, cfg: VLMConfig, num_queries: int, ids: dict[str, int]) -> None:
        super().__init__()
        if cfg.pretrained_path is not None:
            self.backbone = Qwen3VLModel.from_pretrained(
                cfg.pretrained_path, local_files_only=True, attn_implementation=cfg.attn_implementation
            )
        else:
            config = qwen3vl_config(cfg, ids)
            config._attn_implementation = cfg.attn_implementation
            self.backbone = Qwen3VLModel(config)
        if self.backbone.config.image_token_id != ids["image"]:
            raise ValueError(
                f"{cfg.pretrained_path}: config image_token_id={self.backbone.config.image_token_id} but the "
                f"tokenizer's {IMAGE_TOKEN} is {ids['image']}"
            )
        # the language model's DeepStack step takes the image positions as indices (see deepstack_by_index)
        self.backbone.language_model._deepstack_process = deepstack_by_index
        text_config = self.backbone.config.text_config
        self.hidden_size = int(text_config.hidden_size)
        self.num_queries = num_queries
        self.image_token_id = ids["image"]
        std = float(text_config.initializer_range)
        self.queries = nn.Parameter(torch.randn(num_queries, self.hidden_size) * std)  # [Q, H]

    def host_inputs(self, inputs: VLMInputs) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(M-RoPE position ids long [3, B, L], the text attention mask: None or [B, 1, L, L]) on the host, by
        transformers' own functions on the host tensors of `inputs`: what the language model would otherwise
        derive on the device with host reads (get_rope_index's tolist / item, the padding mask's all())."""
        backbone = self.backbone
        position_ids, _ = backbone.get_rope_index(
            inputs.input_ids,
            inputs.mm_token_type_ids,
            image_grid_thw=inputs.image_grid_thw,
            attention_mask=inputs.attention_mask,
        )  # [3, B, L]
        shape = (*inputs.input_ids.shape, 0)  # [B, L, 0]: create_causal_mask reads shape, dtype, device only
        mask = create_causal_mask(
            config=backbone.language_model.config,
            inputs_embeds=torch.empty(shape, dtype=self.queries.dtype),
            attention_mask=inputs.attention_mask,
            past_key_values=None,
        )
        return position_ids, mask

    def forward(self, inputs: VLMInputs) -> torch.Tensor:
        """inputs on the host (VLMInputBuilder) -> float [B, Q, H], the last hidden states at the query
        positions, on the module's device."""
        backbone = self.backbone
        batch_size, length = inputs.input_ids.shape
        if length < self.num_queries:
            raise ValueError(f"prompt length {length} is shorter than the {self.num_queries} queries")
        position_ids, mask = self.host_inputs(inputs)
        device = self.queries.device
        moved = inputs.to(device)
        position_ids = position_ids.to(device, non_blocking=True)
        if mask is not None:
            mask = mask.to(device, non_blocking=True)
        grid = inputs.image_grid_thw
        if is_flash_attention_requested(
            backbone.visual.config
        ):  # its varlen kernel takes cu_seqlens on the device
            grid = grid.to(device)
        embeds = backbone.get_input_embeddings()(moved.input_ids)  # [B, L, H]
        vision = backbone.get_image_features(moved.pixel_values, grid, return_dict=True)
        image_embeds = torch.cat(vision.pooler_output, 0).to(embeds.dtype)  # [N_img, H]
        if inputs.image_index.shape[0] != image_embeds.shape[0]:
            raise ValueError(
                f"{inputs.image_index.shape[0]} image tokens in the prompt, {image_embeds.shape[0]} features"
            )
        flat = embeds.reshape(batch_size * length, -1).index_copy(0, moved.image_index, image_embeds)
        embeds = flat.view(batch_size, length, -1)  # [B, L, H], image features in their prompt slots
        queries = self.queries.to(embeds.dtype)[None].expand(batch_size, -1, -1)  # [B, Q, H]
        embeds = torch.cat([embeds[:, : length - self.num_queries], queries], 1)  # [B, L, H]
        out = backbone.language_model(
            inputs_embeds=embeds,
            attention_mask=mask,
            position_ids=position_ids,
            visual_pos_masks=moved.image_index,  # indices: deepstack_by_index
            deepstack_visual_embeds=vision.deepstack_features,
            use_cache=False,
        )
        return out.last_hidden_state[:, length - self.num_queries :]  # [B, Q, H]
