"""GWM-VLA: the composition of VLM, latent world model and flow-matching action head.

Training (`forward(batch)`): the VLM reads O_0 (all views) + the instruction + T*K latent-action queries
and gives A [B, T, K, H]. The action head is trained with flow matching on the normalised action chunk,
conditioned on A (or on the embodied queries) and s_0. With a cache attached, the world model predicts
p_hat_{1..T} from the ground-truth p_{0..T-1}, r_{0..T-1} and A (teacher forcing). L = L_action + lambda L_wm.

Batch keys consumed (docs/design.md "A training window", batched): observation.images.<view> uint8 [B, H, W, 3],
observation.state [B, Ds], action [B, T, Da], action_is_pad bool [B, T], task list[str], and with a cache
wm.patch_tokens [B, T+1, P, D], wm.register_tokens [B, T, 17, D], wm.is_pad bool [B, T+1]. With
target_view="mixed" the cache keys come per view role instead: wm.wrist.<name> and wm.third_person.<name>;
each sample uses the wrist cache with probability `mixed_wrist_prob`.

Deployment (`predict_action_chunk`): VLM + action head only; no world model, no VGGT.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_model
from torch import nn

from common.contract import VIEW_ROLES
from model.action_head import FlowMatchingActionHead
from model.configs import GWMVLAConfig, config_from_dict
from model.policy_dir import WEIGHTS, read_policy_dir
from model.processor import IMAGE_PREFIX, GWMProcessor, Normalizer
from model.vlm import LatentActionVLM, VLMInputBuilder, load_processing, token_ids
from model.world_model import LatentWorldModel, valid_steps, world_model_loss

WM_KEYS = ("patch_tokens", "register_tokens", "is_pad")
MIXED_ROLES = VIEW_ROLES  # with target_view="mixed": one cache per view role


class GWMVLA(nn.Module):
    """The GWM-VLA policy. `stats`: content of the dataset's stats.json (or None when a checkpoint follows)."""

    def __init__(self, cfg: GWMVLAConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        if cfg.state_dim is None or cfg.action_dim is None:
            raise ValueError(
                f"GWMVLAConfig.state_dim={cfg.state_dim} / action_dim={cfg.action_dim}: give both (the trainer "
                "sets them from the dataset's spec)"
            )
        self.cfg = cfg
        tokenizer, image_processor = load_processing(cfg.vlm)
        ids = token_ids(tokenizer)
        self.vlm = LatentActionVLM(cfg.vlm, cfg.num_queries, ids)
        vocab = int(self.vlm.backbone.config.text_config.vocab_size)
        if len(tokenizer) > vocab:
            raise ValueError(f"tokenizer has {len(tokenizer)} tokens but the VLM's vocab_size is {vocab}")
        hidden = self.vlm.hidden_size
        self.world_model = LatentWorldModel(cfg.world_model, hidden, cfg.queries_per_step, cfg.horizon)
        self.action_head = FlowMatchingActionHead(
            cfg.action_head, hidden, cfg.state_dim, cfg.action_dim, cfg.horizon
        )
        self.normalizer = Normalizer(cfg.state_dim, cfg.action_dim, cfg.normalization)
        if stats is not None:
            self.normalizer.set_stats(stats)
        builder = VLMInputBuilder(tokenizer, image_processor, cfg.vlm.image_size, cfg.num_queries)
        self.processor = GWMProcessor(builder, self.normalizer, cfg.views)
        if cfg.dtype == "bfloat16":  # the normaliser's buffers stay float32
            for module in (self.vlm, self.world_model, self.action_head):
                module.to(torch.bfloat16)
        self._generator: torch.Generator | None = None

    @property
    def device(self) -> torch.device:
        return self.vlm.queries.device

    def encode(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (A [B, T, K, H], action-head conditioning [B, N, H])."""
        cfg = self.cfg
        hidden = self.vlm(self.processor.vlm_inputs(batch))  # [B, Q, H]
        batch_size, _, width = hidden.shape
        num_latent = cfg.horizon * cfg.queries_per_step
        latent = hidden[:, :num_latent].reshape(
            batch_size, cfg.horizon, cfg.queries_per_step, width
        )  # [B,T,K,H]
        cond = hidden[:, :num_latent] if cfg.conditioning == "direct" else hidden[:, num_latent:]  # [B, N, H]
        return latent, cond

    def world_model_targets(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor] | None:
        """The cache tensors of the configured target view, or None when the batch carries no cache."""
        device = self.device
        if self.cfg.target_view != "mixed":
            if "wm.patch_tokens" not in batch:
                return None
            return {k: torch.as_tensor(batch[f"wm.{k}"]).to(device) for k in WM_KEYS}
        if f"wm.{MIXED_ROLES[0]}.patch_tokens" not in batch:
            return None
        per_role = {
            r: {k: torch.as_tensor(batch[f"wm.{r}.{k}"]).to(device) for k in WM_KEYS} for r in MIXED_ROLES
        }
        batch_size = per_role["wrist"]["is_pad"].shape[0]
        use_wrist = torch.rand(batch_size, device=device) < self.cfg.mixed_wrist_prob  # [B]
        out = {}
        for k in WM_KEYS:
            wrist, third = per_role["wrist"][k], per_role["third_person"][k]
            pick = use_wrist.view(-1, *([1] * (wrist.dim() - 1)))  # [B, 1, ...]
            out[k] = torch.where(pick, wrist, third)
        return out

    def world_model_loss(self, latent: torch.Tensor, wm: dict[str, torch.Tensor]) -> torch.Tensor:
        """L_wm from A [B, T, K, H] and the cache tensors (teacher forcing)."""
        patches, registers = wm["patch_tokens"], wm["register_tokens"]  # [B, T+1, P, D], [B, T, 17, D]
        steps = latent.shape[1]
        if patches.shape[1] != steps + 1 or registers.shape[1] != steps:
            raise ValueError(
                f"wm.patch_tokens {tuple(patches.shape)} / wm.register_tokens {tuple(registers.shape)} do not "
                f"match T={steps} (expected T+1 and T steps)"
            )
        pred = self.world_model(latent, registers, patches[:, :steps])  # [B, T, P, D]
        return world_model_loss(pred, patches[:, 1:], valid_steps(wm["is_pad"].bool()))

    def augment(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Training-time image shift (cfg.image_shift): each view of each sample translated by a random
        (dy, dx) in [-s, s]^2 with edge replication; other keys unchanged."""
        shift = self.cfg.image_shift
        out = dict(batch)
        for key in [k for k in batch if k.startswith(IMAGE_PREFIX)]:
            images = torch.as_tensor(batch[key])  # uint8 [B, H, W, 3]
            batch_size, height, width, _ = images.shape
            offsets = torch.randint(-shift, shift + 1, (batch_size, 2))  # [B, 2] (dy, dx)
            rows = (offsets[:, :1] + torch.arange(height)[None]).clamp(
                0, height - 1
            )  # [B, H], edge-replicated
            cols = (offsets[:, 1:] + torch.arange(width)[None]).clamp(0, width - 1)  # [B, W]
            out[key] = images[
                torch.arange(batch_size)[:, None, None], rows[:, :, None], cols[:, None, :]
            ]  # [B, H, W, 3]
        return out

    def forward(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """-> (L = L_action + lambda L_wm, metrics of detached 0-d tensors)."""
        batch = self.processor.to_device(batch, self.device)
        state = self.processor.state(batch, self.device)  # [B, Ds]
        actions, is_pad = self.processor.actions(batch, self.device)  # [B, T, Da], [B, T]
        return self.loss_normalized(batch, state, actions, is_pad)

    def loss_normalized(
        self, batch: Mapping[str, Any], state: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """forward's losses from the state [B, Ds] and action chunk [B, T, Da] normalised already (by forward,
        or by the LeRobot plugin's processors), is_pad bool [B, T]; the images, task and cache from `batch`."""
        cfg = self.cfg
        if self.training and cfg.image_shift > 0:
            batch = self.augment(batch)
        latent, cond = self.encode(batch)
        if self.training and cfg.state_dropout > 0:
            keep = torch.rand(state.shape[0], 1, device=state.device) >= cfg.state_dropout  # [B, 1]
            state = state * keep  # dropped samples see the dataset mean (0 after normalisation)
        if actions.shape[1:] != (cfg.horizon, cfg.action_dim):
            raise ValueError(
                f"batch['action'] has shape {tuple(actions.shape)}; model expects [B, {cfg.horizon}, "
                f"{cfg.action_dim}]"
            )
        loss_action = self.action_head.loss(actions, is_pad, cond, state)
        loss = loss_action
        metrics = {"loss_action": loss_action.detach()}
        wm = self.world_model_targets(batch)
        if wm is None and cfg.wm_loss_weight > 0:
            raise KeyError(
                f"wm_loss_weight={cfg.wm_loss_weight} but the batch has no world-model cache keys "
                f"(target_view={cfg.target_view!r}); attach a cache or set wm_loss_weight=0"
            )
        if wm is not None:
            if cfg.wm_loss_weight > 0:
                loss_wm = self.world_model_loss(latent, wm)
                loss = loss + cfg.wm_loss_weight * loss_wm
            else:  # lambda = 0: reported only; no gradient reaches the world model
                with torch.no_grad():
                    loss_wm = self.world_model_loss(latent.detach(), wm)
            metrics["loss_wm"] = loss_wm.detach()
        metrics["loss"] = loss.detach()
        return loss, metrics

    @torch.no_grad()
    def sample_normalized(self, batch: Mapping[str, Any], state: torch.Tensor) -> torch.Tensor:
        """Batched images uint8 [B, H, W, 3] per view + task list[str], and the *normalised* state [B, Ds] ->
        a sampled chunk [B, T, Da], normalised. The one inference path: `predict_action_chunk` and the LeRobot
        plugin (whose processors normalise) both call it."""
        _, cond = self.encode(batch)
        state = state.to(self.device)
        if self.cfg.state_dropout >= 1.0:  # trained without s_0: deploy without it too
            state = torch.zeros_like(state)
        return self.action_head.sample(cond, state, generator=self._generator)  # [B, T, Da]

    @torch.no_grad()
    def predict_action_chunk(self, observation: Mapping[str, Any]) -> np.ndarray:
        """One observation (images uint8 [H, W, 3], state [Ds], task str) -> float32 [T, Da], robot units."""
        batch = self.processor.batch_observation(observation)
        chunk = self.sample_normalized(batch, self.processor.state(batch, self.device))  # [1, T, Da]
        return self.normalizer.unnormalize_action(chunk)[0].cpu().numpy().astype(np.float32)  # [T, Da]

    def reset(self, seed: int | None = None) -> None:
        """Between episodes: with a seed, the sampling noise of the next episode is reproducible."""
        if seed is None:
            self._generator = None
        else:
            self._generator = torch.Generator(device=self.device).manual_seed(seed)


def load_policy(
    policy_dir: str | Path,
    device: str | torch.device = "cpu",
    model_factory: Callable[[GWMVLAConfig, dict], nn.Module] | None = None,
) -> GWMVLA:
    """An exported policy dir (model.policy_dir: model.safetensors, config.json {"model": ...}, stats.json) in
    eval mode. The weights load strictly: every key and shape must match the config. `model_factory`
    (config, stats) -> module builds another module class from the same folder (tests' stand-ins)."""
    _, model_fields, stats = read_policy_dir(policy_dir)
    cfg = config_from_dict(GWMVLAConfig, model_fields)
    model = (model_factory or GWMVLA)(cfg, stats)
    load_model(model, str(Path(policy_dir) / WEIGHTS), strict=True)
    return model.to(device).eval()  # type: ignore[return-value]  # a factory's module stands in for GWMVLA
