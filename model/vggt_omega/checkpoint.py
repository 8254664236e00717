"""Strict loading of the aggregator (`load_aggregator`) or of aggregator + camera head + dense head
(`load_vggt_omega`, `load_model_state`) from an official VGGT-Omega checkpoint (`.pt` state dict or
safetensors).

Aggregator keys are `aggregator.<name>`; `load_aggregator` drops head keys only when they start with one of
`IGNORED_PREFIXES`, `load_vggt_omega` only those in `MODEL_IGNORED_PREFIXES`. Anything else that does not
match the model (unknown, missing, wrong shape) is an error that lists the keys; a checkpoint without
`camera_head.*` / `dense_head.*` keys cannot load into the full model. `.pt` files are read with
`torch.load(weights_only=True)`: a pickle that holds anything other than tensors and plain containers is
refused. Without an explicit config, both loaders take the config a checkpoint records in its safetensors
metadata (`model.vggt_omega.export`: e.g. the trained embedded encoder), else the 1B-512 one.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import Tensor, nn

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.config import AggregatorConfig
from model.vggt_omega.export import recorded_config
from model.vggt_omega.heads import VGGTOmegaConfig, VGGTOmegaWithHeads

AGGREGATOR_PREFIX = "aggregator."
# Head keys `load_aggregator` drops (`depth_head.` is the pre-rename name of `dense_head.`,
# `alignment_head.` only exists in the 256-text checkpoint).
IGNORED_PREFIXES: tuple[str, ...] = ("camera_head.", "dense_head.", "depth_head.", "alignment_head.")
# Official key renames (vggt-omega docs/checkpoint_key_renames.md) that concern the aggregator.
LEGACY_RENAMES: tuple[tuple[str, str], ...] = (
    ("patch_embed.", "aggregator.patch_embed."),
    ("aggregator.global_blocks.", "aggregator.inter_frame_blocks."),
)
# The full model (`load_vggt_omega`): every key must be one of these parts, except the text alignment head
# of the 256-text checkpoint, which is not implemented.
MODEL_PREFIXES: tuple[str, ...] = (AGGREGATOR_PREFIX, "camera_head.", "dense_head.")
MODEL_IGNORED_PREFIXES: tuple[str, ...] = ("alignment_head.",)
_MAX_LISTED = 20


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Read a flat {key: tensor} dict from `.safetensors` or a torch `.pt`/`.pth`/`.bin` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.suffix == ".safetensors":
        return load_file(str(path), device="cpu")
    if path.suffix not in (".pt", ".pth", ".bin"):
        raise ValueError(
            f"{path}: unknown checkpoint suffix {path.suffix!r} (use .pt, .pth, .bin or .safetensors)"
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=zipfile.is_zipfile(path))
    except pickle.UnpicklingError as error:
        raise ValueError(f"{path}: refusing to unpickle, it holds more than tensors ({error})") from error
    for wrapper in ("model", "state_dict"):  # the official loader accepts both wrappings
        if isinstance(obj, dict) and isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
            break
    if not isinstance(obj, dict):
        raise TypeError(f"{path}: expected a state dict, got {type(obj).__name__}")
    not_tensors = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if not_tensors:
        raise ValueError(f"{path}: entries that are not tensors: {_listing(not_tensors)}")
    return obj


def renamed(key: str) -> str:
    """A checkpoint key under the official renames (`LEGACY_RENAMES`)."""
    for old, new in LEGACY_RENAMES:
        if key.startswith(old) and not key.startswith(new):
            return new + key[len(old) :]
    return key


def split_aggregator_state(state: dict[str, Tensor], source: str) -> tuple[dict[str, Tensor], list[str]]:
    """-> (aggregator state without the prefix, ignored head keys); unknown prefixes raise."""
    aggregator: dict[str, Tensor] = {}
    ignored: list[str] = []
    unknown: list[str] = []
    for key, value in state.items():
        key = renamed(key)
        if key.startswith(AGGREGATOR_PREFIX):
            aggregator[key[len(AGGREGATOR_PREFIX) :]] = value
        elif key.startswith(IGNORED_PREFIXES):
            ignored.append(key)
        else:
            unknown.append(key)
    if unknown:
        raise ValueError(
            f"{source}: {len(unknown)} keys are neither `{AGGREGATOR_PREFIX}*` nor an ignored head "
            f"{IGNORED_PREFIXES}: {_listing(unknown)}"
        )
    return aggregator, ignored


def check_state_matches(model: Aggregator, state: dict[str, Tensor], source: str) -> None:
    """Raise ValueError listing missing, unexpected and wrong-shape keys, and non-finite bias masks."""
    problems = _state_problems(model, state, f" (prefix `{AGGREGATOR_PREFIX}` stripped)")
    if problems:
        raise ValueError(f"{source} does not match the aggregator config:\n  " + "\n  ".join(problems))
    _check_bias_masks(state, source)


def _state_problems(
    model: nn.Module, state: dict[str, Tensor], note: str, group_missing_by: tuple[str, ...] = ()
) -> list[str]:
    """One line per kind of mismatch between `state` and the model's state dict (empty when they fit);
    missing keys get one line per prefix in `group_missing_by`."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong_shape = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {expected[k]}"
        for k in sorted(set(expected) & set(state))
        if tuple(state[k].shape) != expected[k]
    ]
    not_float = [f"{k}: {v.dtype}" for k, v in state.items() if not v.is_floating_point()]
    problems = []
    for prefix in group_missing_by:
        part = [k for k in missing if k.startswith(prefix)]
        if part:
            absent = (
                " (none of them is in the checkpoint)" if not any(k.startswith(prefix) for k in state) else ""
            )
            problems.append(f"{len(part)} missing `{prefix}*` keys{absent}: {_listing(part)}")
    missing = [k for k in missing if not k.startswith(group_missing_by)]
    for label, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong_shape)):
        if keys:
            problems.append(f"{len(keys)} {label}{note}: {_listing(keys)}")
    if not_float:
        problems.append(f"{len(not_float)} non-float tensors: {_listing(not_float)}")
    return problems


def _check_bias_masks(state: dict[str, Tensor], source: str) -> None:
    bad_masks = [k for k, v in state.items() if k.endswith("bias_mask") and not torch.isfinite(v).all()]
    if bad_masks:
        raise ValueError(f"{source}: non-finite bias_mask values in {_listing(bad_masks)}")


def load_aggregator(
    path: str | Path,
    config: AggregatorConfig | None = None,
    device: str | torch.device = "cpu",
) -> Aggregator:
    """Build the aggregator (default: the config `path` records, else the 1B-512 one) and load `path`
    strictly; returns it in eval mode with gradients off, in float32 (cast the checkpoint if it is stored in
    another float dtype)."""
    source = str(path)
    state, _ignored = split_aggregator_state(read_state_dict(path), source)
    if config is None and (recorded := recorded_config(path)) is not None:
        config = recorded.aggregator
    with torch.device("meta"):
        model = Aggregator(config)
    check_state_matches(model, state, source)
    reference = model.state_dict()
    state = {k: v.to(reference[k].dtype) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    model.reset_constants()
    model.requires_grad_(False)
    return model.eval().to(device)


def prepare_model_state(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], list[str]]:
    """Official full-model state dict -> (state with the legacy aggregator renames applied and
    `MODEL_IGNORED_PREFIXES` dropped, the dropped keys); prefixes are kept."""
    prepared: dict[str, Tensor] = {}
    ignored: list[str] = []
    for key, value in state.items():
        key = renamed(key)
        if key.startswith(MODEL_IGNORED_PREFIXES):
            ignored.append(key)
        else:
            prepared[key] = value
    return prepared, ignored


def check_model_state_matches(model: VGGTOmegaWithHeads, state: dict[str, Tensor], source: str) -> None:
    """Raise ValueError naming every missing (per `aggregator.` / `camera_head.` / `dense_head.`),
    unexpected or wrong-shape key, and non-finite bias masks; `state` is `prepare_model_state`'s output."""
    problems = _state_problems(model, state, "", group_missing_by=MODEL_PREFIXES)
    if problems:
        hint = ""
        if any(k.startswith("depth_head.") for k in state):
            hint = "\n  (the checkpoint uses `depth_head.*`, the pre-rename name of `dense_head.*`)"
        raise ValueError(
            f"{source} does not match VGGTOmegaWithHeads (aggregator + camera head + dense head):\n  "
            + "\n  ".join(problems)
            + hint
        )
    _check_bias_masks(state, source)


def load_model_state(
    model: VGGTOmegaWithHeads, state: dict[str, Tensor], source: str = "state dict", assign: bool = False
) -> VGGTOmegaWithHeads:
    """Strictly load an official full-model state dict (`aggregator.*`, `camera_head.*`, `dense_head.*`)
    into `model`, cast to the model's dtypes; a state without head keys raises ValueError naming them."""
    state, _ignored = prepare_model_state(state)
    check_model_state_matches(model, state, source)
    reference = model.state_dict()
    state = {k: v.to(reference[k].dtype) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=assign)
    model.aggregator.reset_constants()
    return model


def load_vggt_omega(
    path: str | Path,
    config: VGGTOmegaConfig | None = None,
    device: str | torch.device = "cpu",
) -> VGGTOmegaWithHeads:
    """Build aggregator + camera head + dense head (default: the config `path` records, else the 1B-512
    one) and load `path` strictly; returns it in eval mode with gradients off, in float32."""
    state = read_state_dict(path)
    config = config if config is not None else recorded_config(path)
    with torch.device("meta"):
        model = VGGTOmegaWithHeads(config)
    load_model_state(model, state, str(path), assign=True)
    model.requires_grad_(False)
    return model.eval().to(device)


def _listing(keys: list[str]) -> str:
    shown = ", ".join(keys[:_MAX_LISTED])
    return shown + (f", ... (+{len(keys) - _MAX_LISTED} more)" if len(keys) > _MAX_LISTED else "")
