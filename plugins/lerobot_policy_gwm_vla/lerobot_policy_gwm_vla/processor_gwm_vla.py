"""The LeRobot pre/post processors of GWM-VLA, saved as LeRobot processor JSON (+ safetensors state).

preprocessor (policy_preprocessor.json):
    rename_observations_processor   LeRobot's own (lerobot-eval's --rename_map lands here)
    gwm_vla_inputs                  the observation is this policy's input layout: every input image key and no
                                    other, observation.state of len(state_input_names) dimensions (else an error
                                    naming the key, before LeRobot's normalizer fails on a bare shape mismatch)
    normalizer_processor            LeRobot's own: observation.state (in the input layout) and, when present, the
                                    action chunk, x_n = (x - mean) / (std + eps)
    gwm_vla_observation             input image keys -> training view names, frames turned to the training
                                    orientation and resized to the view's resolution (uint8 [B, H, W, 3], the
                                    model's input); observation.state reordered BY NAME from the input layout
                                    (state_input_names) to the training one (state_names)
    device_processor                to the policy's device
postprocessor (policy_postprocessor.json):
    unnormalizer_processor          LeRobot's own: the chunk back to robot units, x = x_n * std + mean
    device_processor                to the CPU

The normalizer steps are LeRobot's, under the names lerobot-train's --policy.path / --resume overrides address
(`normalizer_processor`, `unnormalizer_processor`, `device_processor`), but their statistics are the training
code's: `mean` / `std` hold model.processor.Normalizer's offset / scale (mean / max(std, 1e-6), or the
quantile centre / half-width), in the input layout (dimensions the policy does not read: 0 / 1), and eps =
LEROBOT_EPS, which never changes a float32 scale >= 1e-6 — so LeRobot normalises exactly as training does and
predictions through LeRobot are bitwise those of model.gwm_vla. Normalising before the reorder keeps the state
statistics in the layout lerobot-train's dataset statistics come in when it replaces them (--policy.path:
LeRobot's mean / std rule on the new dataset).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    DeviceProcessorStep,
    EnvTransition,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RenameObservationsProcessorStep,
    TransitionKey,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from model.processor import Normalizer
from pipeline.orientation import ORIENTATIONS, reorient
from pipeline.sources.images import resize

from .configuration_gwm_vla import ACTION, IMAGE_PREFIX, STATE, GwmVlaConfig

# below half a float32 ulp of every scale model.processor.Normalizer can hold (>= EPS / 2 = 5e-7, whose half ulp
# is 2.8e-14), so std + LEROBOT_EPS == std exactly; not 0, so statistics lerobot-train substitutes (a constant
# dimension has std 0) never divide by zero
LEROBOT_EPS = 1e-14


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


@ProcessorStepRegistry.register(name="gwm_vla_inputs")
@dataclass
class GwmVlaInputsStep(ProcessorStep):
    """Refuses an observation that is not the policy's input layout, naming the key: an image key it was not
    exported for, a missing one, or an observation.state of another width."""

    image_keys: list[str] = field(default_factory=list)  # the input image keys, observation.images.<key>
    state_input_names: list[str] = field(default_factory=list)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not isinstance(observation, dict):
            raise ValueError("gwm_vla_inputs: the transition has no observation dict")
        known = set(self.image_keys)
        unknown = sorted(k for k in observation if k.startswith(IMAGE_PREFIX) and k not in known)
        if unknown:
            raise KeyError(
                f"gwm_vla: image key(s) {unknown} are not inputs of this policy (inputs: {sorted(known)}; "
                "rename them with --rename_map or export with --lerobot-image-inputs)"
            )
        for key in (*self.image_keys, STATE):
            if key not in observation:
                raise KeyError(f"gwm_vla: observation lacks {key!r} (has {sorted(observation)})")
        width = torch.as_tensor(observation[STATE]).shape[-1]
        if width != len(self.state_input_names):
            raise ValueError(
                f"gwm_vla: {STATE} has {width} dimensions, the policy's input layout "
                f"{self.state_input_names} has {len(self.state_input_names)}"
            )
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"image_keys": self.image_keys, "state_input_names": self.state_input_names}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@ProcessorStepRegistry.register(name="gwm_vla_observation")
@dataclass
class GwmVlaObservationStep(ProcessorStep):
    """Env/robot observation layout -> the training layout, by name (the keys were checked by gwm_vla_inputs)."""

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
        observation = transition[TransitionKey.OBSERVATION]  # checked by gwm_vla_inputs
        out = {k: v for k, v in observation.items() if not k.startswith(IMAGE_PREFIX) and k != STATE}
        for view in self.views:
            key = IMAGE_PREFIX + self.image_inputs[view["name"]]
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
        state = torch.as_tensor(observation[STATE])
        state = state[None] if state.dim() == 1 else state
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


def normalizer_stats(
    stats: dict[str, Any], mode: str, state_names: list[str], state_input_names: list[str], action_dim: int
) -> dict[str, dict[str, torch.Tensor]]:
    """Dataset statistics (stats.json of `pipeline ingest`, or a LeRobot dataset's meta stats: mean / std / q01 /
    q99 per key) -> LeRobot normalizer stats {key: {"mean", "std"}} holding model.processor.Normalizer's offset /
    scale by its own rule (`mode`), the state ones scattered from the training order into the input layout."""
    plain = {
        key: {
            name: np.asarray(torch.as_tensor(v).cpu() if torch.is_tensor(v) else v).tolist()
            for name, v in stats[key].items()
        }
        for key in (STATE, ACTION)
        if isinstance(stats.get(key), dict)
    }
    normalizer = Normalizer(len(state_names), action_dim, mode)
    normalizer.set_stats(plain)  # raises naming a missing key or a wrong length
    offset, scale = torch.zeros(len(state_input_names)), torch.ones(len(state_input_names))
    index = torch.tensor([state_input_names.index(n) for n in state_names], dtype=torch.long)
    offset[index], scale[index] = normalizer.state_offset, normalizer.state_scale
    return {
        STATE: {"mean": offset, "std": scale},
        ACTION: {"mean": normalizer.action_offset.clone(), "std": normalizer.action_scale.clone()},
    }


def make_gwm_vla_pre_post_processors(
    config: GwmVlaConfig, dataset_stats: dict[str, Any] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The processors of `config` with the training statistics (stats.json content) in their state."""
    if dataset_stats is None:
        raise ValueError(
            "gwm_vla processors need the dataset statistics (stats.json, or the dataset's meta stats)"
        )
    model = config.model
    notes = config.dataset.get("notes") or {}
    state_names = config.state_names
    stats = normalizer_stats(
        dataset_stats,
        model.get("normalization", "mean_std"),
        state_names,
        list(config.state_input_names),
        int(model["action_dim"]),
    )
    state = {STATE: PolicyFeature(type=FeatureType.STATE, shape=(len(config.state_input_names),))}
    action = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(int(model["action_dim"]),))}
    norm_map = dict(config.normalization_mapping)
    modes = {kind: norm_map.get(kind) for kind in (FeatureType.STATE.value, FeatureType.ACTION.value)}
    if any(mode != NormalizationMode.MEAN_STD for mode in modes.values()):
        raise ValueError(
            f"gwm_vla: normalization_mapping {modes}; the processors hold the model's offset / scale as "
            "MEAN_STD statistics (STATE and ACTION must be MEAN_STD)"
        )
    pre = [
        RenameObservationsProcessorStep(rename_map={}),
        GwmVlaInputsStep(
            image_keys=[
                IMAGE_PREFIX + config.image_inputs[v["name"]]
                for v in config.views
                if v["name"] in config.image_inputs
            ],
            state_input_names=list(config.state_input_names),
        ),
        NormalizerProcessorStep(
            features={**state, **action}, norm_map=norm_map, stats=stats, eps=LEROBOT_EPS
        ),
        GwmVlaObservationStep(
            views=[{k: v[k] for k in ("name", "height", "width")} for v in config.views],
            image_inputs=dict(config.image_inputs),
            image_orientation=config.image_orientation,
            training_orientation=str(notes.get("orientation", "upright")),
            state_input_names=list(config.state_input_names),
            state_names=state_names,
        ),
        DeviceProcessorStep(device=config.device),
    ]
    post = [
        UnnormalizerProcessorStep(features=action, norm_map=norm_map, stats=stats, eps=LEROBOT_EPS),
        DeviceProcessorStep(device="cpu"),
    ]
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
