"""A VGGT-Omega model (aggregator + camera head + dense head) as a checkpoint in the official key layout that
says its own size.

`save_vggt_omega` writes `model.state_dict()` -- the official keys `aggregator.*`, `camera_head.*`,
`dense_head.*`, float32 -- as safetensors with one header metadata entry, `vggt_omega`: JSON (sorted keys) of
`config` (the model's config in the parity fixtures' `config.json` layout, which
`VGGTOmegaConfig.from_fixture_config` reads) and `note` (what the weights are). One entry, because safetensors
writes several in no fixed order: the same weights always give the same bytes (a cache id holds their sha256). `recorded_config` reads the config back; the strict loaders
(`load_aggregator`, `load_vggt_omega`) use it when no config is given, so a checkpoint smaller than the 1B
model loads through the same code as the real weights (whose `.pt` file records none: the 1B-512 default).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from safetensors import safe_open
from safetensors.torch import save_file

from model.vggt_omega.config import AggregatorConfig
from model.vggt_omega.heads import VGGTOmegaConfig, VGGTOmegaWithHeads

METADATA_KEY = "vggt_omega"  # safetensors metadata: JSON {"config": fixture layout, "note": str}


def aggregator_fixture_config(config: AggregatorConfig) -> dict[str, Any]:
    """The `aggregator` section (with its `backbone` and `image_normalization`) of a heads fixture config."""
    backbone = config.backbone
    return {
        "patch_size": config.patch_size,
        "embed_dim": config.embed_dim,
        "depth": config.depth,
        "num_heads": config.num_heads,
        "mlp_ratio": config.mlp_ratio,
        "num_register_tokens": config.num_register_tokens,
        "patch_token_start": config.patch_token_start,
        "register_attention_block_indices": list(config.register_attention_block_indices),
        "cached_layer_indices": list(config.cached_layer_indices),
        "rope": {"base": config.rope_base, "normalize_coords": config.rope_normalize_coords},
        "layer_norm_eps": config.layer_norm_eps,
        "backbone": {
            "embed_dim": backbone.embed_dim,
            "depth": backbone.depth,
            "num_heads": backbone.num_heads,
            "ffn_ratio": backbone.ffn_ratio,
            "n_storage_tokens": backbone.n_storage_tokens,
            "rope": {"base": backbone.rope_base, "normalize_coords": backbone.rope_normalize_coords},
            "layer_norm_eps": backbone.layer_norm_eps,
        },
        "image_normalization": {"mean": list(config.image_mean), "std": list(config.image_std)},
    }


def fixture_config(config: VGGTOmegaConfig) -> dict[str, Any]:
    """`config` in the heads fixtures' `config.json` layout; raises ValueError when reading it back
    (`VGGTOmegaConfig.from_fixture_config`) would not give `config` (a field that layout does not carry)."""
    dense = config.dense_head
    out = {
        "aggregator": aggregator_fixture_config(config.aggregator),
        "camera_head": {
            "dim_in": config.camera_head.dim_in,
            "trunk": {
                "depth": config.camera_head.trunk_depth,
                "num_heads": config.camera_head.num_heads,
                "ffn_ratio": config.camera_head.mlp_ratio,
            },
        },
        "dense_head": {
            "dim_in": dense.dim_in,
            "patch_size": dense.patch_size,
            "features": dense.features,
            "out_channels": list(dense.out_channels),
            "intermediate_layer_idx": list(dense.intermediate_layer_idx),
            "pos_embed": {"ratio": dense.pos_embed_ratio},
        },
    }
    back = VGGTOmegaConfig.from_fixture_config(out)
    if back != config:
        raise ValueError(
            f"the fixture config layout does not carry this config: {config} reads back as {back}"
        )
    return out


def save_vggt_omega(model: VGGTOmegaWithHeads, path: str | Path, note: str) -> Path:
    """Write `model` (float32 state dict, official keys) and its config to `path` (.safetensors), atomically
    (a temporary name in the same folder, then rename)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"{path}: the encoder checkpoint is written as .safetensors")
    state = {k: v.detach().to("cpu").float().contiguous() for k, v in model.state_dict().items()}
    described = {"config": fixture_config(model.config), "note": note}
    metadata = {METADATA_KEY: json.dumps(described, sort_keys=True)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        save_file(state, str(tmp), metadata=metadata)
        os.chmod(tmp, 0o644)  # safetensors creates the file private (0600); a checkpoint is shared
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _recorded(path: str | Path) -> dict[str, Any]:
    """The `vggt_omega` metadata of a .safetensors checkpoint ({} for none, or another format)."""
    if Path(path).suffix != ".safetensors":
        return {}
    with safe_open(str(path), framework="pt") as f:
        text = (f.metadata() or {}).get(METADATA_KEY)
    if text is None:
        return {}
    try:
        recorded = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: metadata {METADATA_KEY!r} is not JSON ({e})") from e
    if not isinstance(recorded, dict):
        raise ValueError(f"{path}: metadata {METADATA_KEY!r} is not a JSON object")
    return recorded


def recorded_config(path: str | Path) -> VGGTOmegaConfig | None:
    """The config a checkpoint records (`save_vggt_omega`), None for one without (the official `.pt`);
    a recorded config that does not parse raises ValueError naming the file."""
    config = _recorded(path).get("config")
    if config is None:
        return None
    try:
        return VGGTOmegaConfig.from_fixture_config(config)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"{path}: metadata {METADATA_KEY}.config is not a usable VGGT-Omega config ({e})"
        ) from e


def recorded_note(path: str | Path) -> str | None:
    """The `note` a checkpoint records (`save_vggt_omega`), None for one without."""
    note = _recorded(path).get("note")
    return None if note is None else str(note)
