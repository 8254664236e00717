"""The one processor of GWM-VLA, shared by training and inference.

It turns a batch (docs/design.md "A training window", batched) or one observation into model inputs:
- state and action normalised with the dataset statistics (`stats.json` of `pipeline ingest`, keys
  "observation.state" and "action", each with mean/std/q01/q99 lists);
  "mean_std": x_n = (x - mean) / max(std, eps); "quantile": x_n = 2 (x - q01) / max(q99 - q01, eps) - 1
  (no clipping); eps = 1e-6 keeps constant dimensions finite. `unnormalize_action` inverts it exactly.
- the VLM prompt and pixels (model.vlm.VLMInputBuilder) from `observation.images.<view>` and `task`.
The statistics live in buffers of `Normalizer`, so a checkpoint's state dict carries them.

Nothing here reads a device tensor on the host (a GPU would stall): the "statistics are set" check is a Python
flag set where the buffers are (set_stats, load_state_dict), and the batch goes to the device with
non-blocking copies (`to_device`); the images stay on the host, where the VLM prompt is built from them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from common.contract import ACTION_KEY, IMAGE_PREFIX, STATE_KEY
from model.vlm import VLMInputBuilder, VLMInputs

EPS = 1e-6


class Normalizer(nn.Module):
    """Per-dimension normalisation of state and action from dataset statistics (float32 buffers)."""

    state_offset: torch.Tensor  # [Ds] mean or (q01 + q99) / 2
    state_scale: torch.Tensor  # [Ds] std or (q99 - q01) / 2
    action_offset: torch.Tensor  # [Da]
    action_scale: torch.Tensor  # [Da]
    loaded: torch.Tensor  # bool scalar: statistics were set (in the state dict; `stats_set` mirrors it)

    def __init__(self, state_dim: int, action_dim: int, mode: str) -> None:
        super().__init__()
        if mode not in ("mean_std", "quantile"):
            raise ValueError(f"normalization mode {mode!r}; expected 'mean_std' or 'quantile'")
        self.mode = mode
        self.stats_set = False  # the host's copy of `loaded`, read by every (un)normalisation
        for key, dim in (("state", state_dim), ("action", action_dim)):
            self.register_buffer(f"{key}_offset", torch.zeros(dim))  # mean or (q01 + q99) / 2
            self.register_buffer(f"{key}_scale", torch.ones(dim))  # std or (q99 - q01) / 2
        self.register_buffer("loaded", torch.zeros((), dtype=torch.bool))

    def set_stats(self, stats: Mapping[str, Mapping[str, Sequence[float]]]) -> None:
        """Fill the buffers from stats.json content; raises naming the missing key or a wrong length."""
        for key, feature in (("state", STATE_KEY), ("action", ACTION_KEY)):
            if feature not in stats or stats[feature] is None:
                raise KeyError(f"dataset stats have no {feature!r} entry (keys: {sorted(stats)})")
            entry = stats[feature]
            names = ("mean", "std") if self.mode == "mean_std" else ("q01", "q99")
            for name in names:
                if name not in entry:
                    raise KeyError(
                        f"dataset stats[{feature!r}] has no {name!r} (needed by mode {self.mode!r})"
                    )
            a, b = (torch.as_tensor(np.asarray(entry[n], dtype=np.float64)).float() for n in names)
            dim = getattr(self, f"{key}_offset").shape[0]
            if a.shape != (dim,) or b.shape != (dim,):
                raise ValueError(
                    f"dataset stats[{feature!r}][{names}] have shape {tuple(a.shape)}, model expects ({dim},)"
                )
            if self.mode == "mean_std":
                offset, scale = a, b.clamp(min=EPS)
            else:
                offset, scale = (a + b) / 2, ((b - a) / 2).clamp(min=EPS / 2)
            getattr(self, f"{key}_offset").copy_(offset)
            getattr(self, f"{key}_scale").copy_(scale)
        self.loaded.fill_(True)
        self.stats_set = True

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        """load_state_dict: the buffers, then `stats_set` from the loaded flag (one host read, at load time)."""
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        if prefix + "loaded" in state_dict and self.loaded.device.type != "meta":
            self.stats_set = bool(self.loaded)

    def _check(self) -> None:
        if not self.stats_set:
            raise RuntimeError(
                "Normalizer has no dataset statistics: pass stats to GWMVLA or load a checkpoint"
            )

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        self._check()
        return (state.float() - self.state_offset.float()) / self.state_scale.float()  # [..., Ds]

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        self._check()
        return (action.float() - self.action_offset.float()) / self.action_scale.float()  # [..., Da]

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        self._check()
        return action.float() * self.action_scale.float() + self.action_offset.float()  # [..., Da]


class GWMProcessor:
    """Batch/observation -> model inputs; one instance per model, used by forward and predict."""

    def __init__(
        self, builder: VLMInputBuilder, normalizer: Normalizer, views: tuple[str, ...] | None
    ) -> None:
        self.builder = builder
        self.normalizer = normalizer
        self.views = views

    def view_names(self, batch: Mapping[str, Any]) -> list[str]:
        """The configured views, or every observation.images.* key sorted by name."""
        present = sorted(k[len(IMAGE_PREFIX) :] for k in batch if k.startswith(IMAGE_PREFIX))
        if self.views is None:
            if not present:
                raise KeyError(f"no {IMAGE_PREFIX}<view> key in the batch (keys: {sorted(batch)})")
            return present
        missing = [v for v in self.views if v not in present]
        if missing:
            raise KeyError(f"batch lacks {[IMAGE_PREFIX + v for v in missing]} (has views {present})")
        return list(self.views)

    @staticmethod
    def to_device(batch: Mapping[str, Any], device) -> dict[str, Any]:
        """Every tensor of the batch but the images on `device`, copied without blocking the host (a blocking
        host-to-device copy waits for the device's queue); the images stay where the prompt is built."""
        return {
            k: v.to(device, non_blocking=True) if torch.is_tensor(v) and not k.startswith(IMAGE_PREFIX) else v
            for k, v in batch.items()
        }

    def vlm_inputs(self, batch: Mapping[str, Any]) -> VLMInputs:
        """images uint8 [B, H, W, 3] per view + task list[str] -> VLMInputs on the host (LatentActionVLM moves
        them to its device)."""
        tasks = batch["task"]
        if isinstance(tasks, str):
            raise TypeError("batch['task'] must be a list of strings (one per sample), got a str")
        views = [torch.as_tensor(batch[IMAGE_PREFIX + v]) for v in self.view_names(batch)]
        return self.builder(views, list(tasks))

    def state(self, batch: Mapping[str, Any], device) -> torch.Tensor:
        """observation.state [B, Ds] -> normalised float32 [B, Ds] on `device`."""
        return self.normalizer.normalize_state(torch.as_tensor(batch[STATE_KEY]).to(device))

    def actions(self, batch: Mapping[str, Any], device) -> tuple[torch.Tensor, torch.Tensor]:
        """action [B, T, Da], action_is_pad [B, T] -> (normalised float32 [B, T, Da], bool [B, T])."""
        action = torch.as_tensor(batch[ACTION_KEY]).to(device)
        is_pad = torch.as_tensor(batch["action_is_pad"]).to(device=device, dtype=torch.bool)
        return self.normalizer.normalize_action(action), is_pad

    @staticmethod
    def batch_observation(observation: Mapping[str, Any]) -> dict[str, Any]:
        """One unbatched observation (images [H, W, 3], state [Ds], task str) -> a batch of 1."""
        out: dict[str, Any] = {}
        for key, value in observation.items():
            if key.startswith(IMAGE_PREFIX) or key == STATE_KEY:
                value = torch.as_tensor(np.asarray(value))
                expected = 3 if key.startswith(IMAGE_PREFIX) else 1
                if value.dim() == expected:
                    value = value[None]
                elif value.dim() != expected + 1 or value.shape[0] != 1:
                    raise ValueError(
                        f"observation[{key!r}] has shape {tuple(value.shape)}; expected one sample"
                    )
                out[key] = value
        task = observation.get("task")
        if task is None:
            raise KeyError(f"observation has no 'task' (keys: {sorted(observation)})")
        out["task"] = [task] if isinstance(task, str) else list(task)
        return out
