"""`GwmVlaPolicy`: model.gwm_vla.GWMVLA as a LeRobot PreTrainedPolicy (no second copy of the model).

The batch it sees comes out of its preprocessor (processor_gwm_vla.py): images uint8 [B, H, W, 3] under the
training view names, observation.state normalised and in the training order, task list[str]. It returns
normalised chunks; the postprocessor turns them into robot units.

model.safetensors holds GWMVLA's own state dict (no "model." prefix), the file `python -m train.export`
writes for the project's loader, so one exported folder serves LeRobot (`--policy.path`) and
`model.gwm_vla.load_policy` / `sim_eval` alike. Weights load strictly.

Training through LeRobot (`lerobot-train`) runs GWMVLA's own training loss on the processors' normalised state
and chunk (`GWMVLA.loss_normalized`: the image shift and state dropout of the recipe included). LeRobot datasets
carry no VGGT-Omega cache, so L_wm is off (the model is built with wm_loss_weight = 0, as train/pretrain.py
without a cache) and the world model is frozen: it gets no gradient, and DDP (`accelerate launch`) refuses
parameters without one. The config.json LeRobot saves keeps the recipe's wm_loss_weight.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import deque
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import save_torch_state_dict
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME
from safetensors.torch import load_model, save_model
from torch import Tensor

from model.configs import GWMVLAConfig, config_from_dict
from model.gwm_vla import GWMVLA
from model.policy_dir import WEIGHTS

from .configuration_gwm_vla import ACTION, POLICY_TYPE, STATE, GwmVlaConfig

MODEL_PREFIX = "model."  # the GWMVLA inside the policy
WEIGHTS_PATTERN = WEIGHTS.replace(".safetensors", "{suffix}.safetensors")  # save_torch_state_dict's file name
PROCESSOR_FILES = (f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json")


def check_policy_dir(path: str | Path) -> None:
    """A local LeRobot policy folder of this type with its processor files, or a ValueError /
    FileNotFoundError that names what is wrong."""
    path = Path(path)
    config = path / "config.json"
    if not config.is_file():
        raise FileNotFoundError(f"{path}: no config.json (not a policy folder)")
    kind = json.loads(config.read_text()).get("type")
    if kind != POLICY_TYPE:
        raise ValueError(f"{config}: policy type {kind!r}, not {POLICY_TYPE!r} (another policy's folder)")
    for name in (WEIGHTS, *PROCESSOR_FILES):
        if not (path / name).is_file():
            hint = " (export with: python -m train.export CKPT --out DIR --format lerobot)"
            raise FileNotFoundError(f"{path}: no {name}{hint}")


class GwmVlaPolicy(PreTrainedPolicy):
    config_class = GwmVlaConfig
    name = POLICY_TYPE

    def __init__(self, config: GwmVlaConfig, **kwargs: Any) -> None:
        if not isinstance(config, GwmVlaConfig):
            raise ValueError(
                f"GwmVlaPolicy needs a {POLICY_TYPE!r} config, got type {getattr(config, 'type', type(config))!r}"
            )
        super().__init__(config)
        if not config.model:
            raise ValueError(
                f"{POLICY_TYPE}: the config has no model; build a fresh policy from a dataset (lerobot-train "
                "--policy.type=gwm_vla --policy.model_config=NAME) or load an exported one (--policy.path)"
            )
        config.validate_features()
        model_cfg = config_from_dict(GWMVLAConfig, config.model)
        self.model = GWMVLA(dataclasses.replace(model_cfg, wm_loss_weight=0.0))  # no cache: L_wm off
        self.model.world_model.requires_grad_(False)
        self.reset()

    # --- LeRobot policy interface ---

    def reset(self) -> None:
        """Between episodes: clears the action queue; with config.seed, reseeds the sampling noise."""
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self.model.reset(self.config.seed)

    def get_optim_params(self) -> Any:
        return self.parameters()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """L_action on a preprocessed LeRobot batch (normalised state and action chunk [B, T, Da],
        action_is_pad). The world-model loss needs the VGGT-Omega cache, which LeRobot datasets do not carry:
        train with train/pretrain.py for L = L_action + lambda L_wm."""
        for key in (STATE, ACTION, "action_is_pad"):
            if key not in batch:
                raise KeyError(f"gwm_vla forward: the batch lacks {key!r} (has {sorted(batch)})")
        device = self.model.device
        loss, metrics = self.model.loss_normalized(
            batch,
            batch[STATE].to(device, non_blocking=True).float(),
            batch[ACTION].to(device, non_blocking=True).float(),
            batch["action_is_pad"].to(device, non_blocking=True).bool(),
        )
        return loss, {"loss_action": metrics["loss_action"].item()}  # LeRobot logs floats (it reads loss too)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """-> normalised chunk [B, T, Da] (the postprocessor unnormalises)."""
        self.eval()
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError("gwm_vla: the batch has no 'task' (the instruction)")
        model_batch: dict[str, Any] = dict(batch)
        model_batch["task"] = [tasks] if isinstance(tasks, str) else list(tasks)
        return self.model.sample_normalized(model_batch, batch[STATE].float()).float()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """The next action [B, Da] of the queue; a new chunk is predicted when it is empty."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch)  # [B, T, Da]
            self._queue.extend(chunk.transpose(0, 1)[: self.config.n_action_steps])
        return self._queue.popleft()

    # --- files: GWMVLA's own state dict, strict ---

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """config.json + model.safetensors with GWMVLA's own names; `state_dict`: the policy's, gathered by the
        caller (lerobot-train under FSDP), keys "model.<name>"."""
        self.config._save_pretrained(save_directory)
        if state_dict is None:
            save_model(self.model, str(save_directory / WEIGHTS))
            return
        foreign = sorted(k for k in state_dict if not k.startswith(MODEL_PREFIX))
        if foreign:
            raise ValueError(f"gwm_vla: state dict entries outside the model: {foreign[:5]}")
        own = {k[len(MODEL_PREFIX) :]: v for k, v in state_dict.items()}
        total = sum(t.numel() * t.element_size() for t in own.values())  # one file, as save_model writes
        save_torch_state_dict(
            own, str(save_directory), filename_pattern=WEIGHTS_PATTERN, max_shard_size=total + 1
        )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs: Any):
        if os.path.isdir(pretrained_name_or_path):
            check_policy_dir(pretrained_name_or_path)
        return super().from_pretrained(pretrained_name_or_path, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        load_model(model.model, model_file, strict=True, device=str(map_location or "cpu"))
        return model
