"""The LeRobot pre/post processors of GWM-VLA, saved as LeRobot processor JSON (+ safetensors state).

preprocessor (policy_preprocessor.json):
    rename_observations_processor   LeRobot's own (lerobot-eval's --rename_map lands here)
    gwm_vla_observation             input image keys -> training view names, frames turned to the training
                                    orientation and resized to the view's resolution (uint8 [B, H, W, 3], the
                                    model's input); observation.state reordered BY NAME from the input layout
                                    (state_input_names) to the training one (state_names)
    device_processor                to the policy's device
    gwm_vla_normalize               state (and action, when present) with the training statistics
postprocessor (policy_postprocessor.json):
    gwm_vla_unnormalize             the chunk back to robot units
    device_processor                to the CPU

The (un)normalisation is model.processor.Normalizer itself (its buffers are the steps' state), so predictions
through LeRobot are bitwise those of model.gwm_vla. LeRobot's NormalizerProcessorStep is not used: its
mean/std rule divides by std + 1e-8 where training divides by max(std, 1e-6).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    DeviceProcessorStep,
    EnvTransition,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    TransitionKey,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from model.processor import Normalizer
from pipeline.orientation import ORIENTATIONS, reorient
from pipeline.sources.images import resize

from .configuration_gwm_vla import ACTION, IMAGE_PREFIX, STATE, GwmVlaConfig

NORMALIZER_KEYS = ("state_offset", "state_scale", "action_offset", "action_scale")


def to_uint8_hwc(image: torch.Tensor, key: str) -> np.ndarray:
    """LeRobot's float [B, 3, H, W] in [0, 1] (or uint8 [B, H, W, 3]) -> uint8 [B, H, W, 3]."""
    if image.dim() == 3:
        image = image[None]
    if image.dim() != 4:
        raise ValueError(f"gwm_vla: {key} has shape {tuple(image.shape)}; expected [B, 3, H, W]")
    if image.dtype == torch.uint8 and image.shape[-1] == 3:
        return image.cpu().numpy()
    if image.shape[1] != 3:
        raise ValueError(f"gwm_vla: {key} has shape {tuple(image.shape)}; expected [B, 3, H, W]")
    # LeRobot turns uint8 frames into x / 255; rounding x * 255 gives the integers back exactly
    return (image.float().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()


@ProcessorStepRegistry.register(name="gwm_vla_observation")
@dataclass
class GwmVlaObservationStep(ProcessorStep):
    """Env/robot observation layout -> the training layout (by name; unknown or missing keys are errors)."""

    views: list[dict[str, Any]] = field(default_factory=list)  # training views: name, height, width
    image_inputs: dict[str, str] = field(default_factory=dict)  # view name -> input image key
    image_orientation: str = "upright"  # how the input frames are turned
    training_orientation: str = "upright"  # how the training frames were turned (dataset notes.orientation)
    state_input_names: list[str] = field(default_factory=list)
    state_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name, value in (
            ("image_orientation", self.image_orientation),
            ("training", self.training_orientation),
        ):
            if value not in ORIENTATIONS:
                raise ValueError(f"gwm_vla_observation: {name}={value!r}; expected one of {ORIENTATIONS}")
        unfed = [v["name"] for v in self.views if v["name"] not in self.image_inputs]
        if unfed:
            raise ValueError(f"gwm_vla_observation: views {unfed} have no input image key (image_inputs)")
        missing = [n for n in self.state_names if n not in self.state_input_names]
        if missing:
            raise ValueError(
                f"gwm_vla_observation: the policy's state names {missing} are not in the input state layout "
                f"{self.state_input_names}"
            )
        self._index = torch.tensor(
            [self.state_input_names.index(n) for n in self.state_names], dtype=torch.long
        )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not isinstance(observation, dict):
            raise ValueError("gwm_vla_observation: the transition has no observation dict")
        known = {IMAGE_PREFIX + key for key in self.image_inputs.values()}
        unknown = sorted(k for k in observation if k.startswith(IMAGE_PREFIX) and k not in known)
        if unknown:
            raise KeyError(
                f"gwm_vla: image key(s) {unknown} are not inputs of this policy (inputs: {sorted(known)}; "
                "rename them with --rename_map or export with --lerobot-image-inputs)"
            )
        out = {k: v for k, v in observation.items() if not k.startswith(IMAGE_PREFIX) and k != STATE}
        for view in self.views:
            key = IMAGE_PREFIX + self.image_inputs[view["name"]]
            if key not in observation:
                raise KeyError(
                    f"gwm_vla: observation lacks {key!r} (view {view['name']!r}; has {sorted(observation)})"
                )
            frames = reorient(
                to_uint8_hwc(torch.as_tensor(observation[key]), key),
                self.image_orientation,
                self.training_orientation,
            )
            frames = np.stack(
                [resize(np.ascontiguousarray(f), int(view["height"]), int(view["width"])) for f in frames]
            )
            out[IMAGE_PREFIX + view["name"]] = torch.from_numpy(
                np.ascontiguousarray(frames)
            )  # uint8 [B, H, W, 3]
        if STATE not in observation:
            raise KeyError(f"gwm_vla: observation lacks {STATE!r} (has {sorted(observation)})")
        state = torch.as_tensor(observation[STATE])
        state = state[None] if state.dim() == 1 else state
        if state.shape[-1] != len(self.state_input_names):
            raise ValueError(
                f"gwm_vla: {STATE} has {state.shape[-1]} dimensions, the policy's input layout "
                f"{self.state_input_names} has {len(self.state_input_names)}"
            )
        out[STATE] = state[..., self._index.to(state.device)]
        new = dict(transition)
        new[TransitionKey.OBSERVATION] = out
        return new

    def get_config(self) -> dict[str, Any]:
        return {
            "views": self.views,
            "image_inputs": self.image_inputs,
            "image_orientation": self.image_orientation,
            "training_orientation": self.training_orientation,
            "state_input_names": self.state_input_names,
            "state_names": self.state_names,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


class _NormalizerStep(ProcessorStep):
    """A step whose state is a model.processor.Normalizer's buffers (state_dict -> safetensors)."""

    def __init__(self, mode: str = "mean_std", state_dim: int = 1, action_dim: int = 1) -> None:
        self.mode, self.state_dim, self.action_dim = mode, state_dim, action_dim
        self.normalizer = Normalizer(state_dim, action_dim, mode)

    def get_config(self) -> dict[str, Any]:
        return {"mode": self.mode, "state_dim": self.state_dim, "action_dim": self.action_dim}

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self.normalizer, k).detach().clone() for k in NORMALIZER_KEYS}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = [k for k in NORMALIZER_KEYS if k not in state]
        if missing:
            raise KeyError(f"{type(self).__name__}: processor state lacks {missing}")
        for key in NORMALIZER_KEYS:
            getattr(self.normalizer, key).copy_(state[key])
        self.normalizer.loaded.fill_(True)

    def set_stats(self, stats: dict[str, Any]) -> None:
        """stats.json content (lists or tensors) -> the buffers, by Normalizer.set_stats's own rule."""
        plain = {
            k: {
                n: np.asarray(torch.as_tensor(v).cpu() if torch.is_tensor(v) else v).tolist()
                for n, v in entry.items()
            }
            for k, entry in stats.items()
            if isinstance(entry, dict)
        }
        self.normalizer.set_stats(plain)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="gwm_vla_normalize")
class GwmVlaNormalizeStep(_NormalizerStep):
    def __call__(self, transition: EnvTransition) -> EnvTransition:
        new = dict(transition)
        observation = dict(transition.get(TransitionKey.OBSERVATION) or {})
        if STATE in observation:
            observation[STATE] = self.normalizer.to(observation[STATE].device).normalize_state(
                observation[STATE]
            )
        new[TransitionKey.OBSERVATION] = observation
        action = transition.get(TransitionKey.ACTION)
        if isinstance(action, torch.Tensor):  # training batches
            new[TransitionKey.ACTION] = self.normalizer.to(action.device).normalize_action(action)
        return new


@ProcessorStepRegistry.register(name="gwm_vla_unnormalize")
class GwmVlaUnnormalizeStep(_NormalizerStep):
    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if not isinstance(action, torch.Tensor):
            raise ValueError("gwm_vla_unnormalize: the transition has no action tensor")
        new = dict(transition)
        new[TransitionKey.ACTION] = self.normalizer.to(action.device).unnormalize_action(action)
        return new


def make_gwm_vla_pre_post_processors(
    config: GwmVlaConfig, dataset_stats: dict[str, Any] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The processors of `config` with the training statistics (stats.json content) in their state."""
    model = config.model
    notes = config.dataset.get("notes") or {}
    dims = {
        "mode": model.get("normalization", "mean_std"),
        "state_dim": int(model["state_dim"]),
        "action_dim": int(model["action_dim"]),
    }
    normalize, unnormalize = GwmVlaNormalizeStep(**dims), GwmVlaUnnormalizeStep(**dims)
    if dataset_stats is not None:
        normalize.set_stats(dataset_stats)
        unnormalize.set_stats(dataset_stats)
    pre = [
        RenameObservationsProcessorStep(rename_map={}),
        GwmVlaObservationStep(
            views=[{k: v[k] for k in ("name", "height", "width")} for v in config.views],
            image_inputs=dict(config.image_inputs),
            image_orientation=config.image_orientation,
            training_orientation=str(notes.get("orientation", "upright")),
            state_input_names=list(config.state_input_names),
            state_names=config.state_names,
        ),
        DeviceProcessorStep(device=config.device),
        normalize,
    ]
    post = [unnormalize, DeviceProcessorStep(device="cpu")]
    return (
        PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
            steps=pre, name=POLICY_PREPROCESSOR_DEFAULT_NAME
        ),
        PolicyProcessorPipeline[PolicyAction, PolicyAction](
            steps=post,
            name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
            to_transition=policy_action_to_transition,
            to_output=transition_to_policy_action,
        ),
    )


__all__ = ["ACTION", "make_gwm_vla_pre_post_processors"]
