"""`GwmVlaConfig`: the LeRobot config of an exported GWM-VLA policy (`"type": "gwm_vla"` in config.json).

The same config.json is the project's own policy config (model.policy_dir): `model` holds the GWMVLAConfig
fields, `dataset` the training data's spec (views with name/role/resolution, state_names, action_names,
notes incl. orientation), `source`/`step`/`recipe` the checkpoint it came from. LeRobot's fields describe what
arrives from the env or robot (`input_features`, keyed as the env/robot names them) and what leaves
(`output_features`: `action`); the preprocessor's `gwm_vla_observation` step maps the one onto the other by
name (processor_gwm_vla.py).

A fresh policy (`lerobot-train --policy.type=gwm_vla --policy.model_config=NAME`) takes `model` from the
model.configs config NAME (`tiny`, `paper`; LeRobot reads the horizon before it opens the dataset); LeRobot's make_policy then
hands the dataset's features to `set_dataset_feature_metadata`, which sets state_dim / action_dim from them (as
train/pretrain.py's sizes_from_data) and builds `dataset` (views = the camera keys, names as `pipeline ingest
lerobot` gives them), so the folder LeRobot saves describes the policy as an export does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from common.contract import ACTION_KEY as ACTION
from common.contract import IMAGE_PREFIX
from common.contract import STATE_KEY as STATE
from model.configs import CONFIGS

POLICY_TYPE = "gwm_vla"


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class GwmVlaConfig(PreTrainedConfig):
    model: dict[str, Any] = field(default_factory=dict)
    """GWMVLAConfig fields (model.configs), as train.export writes them"""
    dataset: dict[str, Any] = field(default_factory=dict)
    """the training dataset's spec: views [{name, role, height, width}], state_names, action_names, notes"""
    image_inputs: dict[str, str] = field(default_factory=dict)
    """training view name -> the input image key that feeds it (observation.images.<key>)"""
    image_orientation: str = "upright"
    """how the input frames are turned (pipeline.orientation: upright | rotate180)"""
    state_input_names: list[str] = field(default_factory=list)
    """the names of the incoming observation.state dimensions, in order; the policy picks its own by name"""
    n_action_steps: int = 5
    """actions executed from each predicted chunk before the next query (select_action's queue)"""
    seed: int | None = None
    """seed of the sampling noise, set at every reset (None: torch's global RNG)"""
    source: str | None = None
    """the checkpoint this policy was exported from"""
    step: int | None = None
    recipe: str | None = None
    """the train/recipes.py recipe of the checkpoint an export came from (provenance only)"""
    model_config: str | None = None
    """a fresh policy's model: a model.configs config name (tiny, paper); the plugin does not import train/"""
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # the model normalises pixels itself (Qwen3-VL's processor)
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    """LeRobot's normalizer steps (processor_gwm_vla.py: mean / std hold model.processor.Normalizer's offset /
    scale, whatever the model's mode); lerobot-train --policy.path re-normalises by it with the dataset's stats"""

    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 0.01
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 10_000

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.model and self.model_config is not None:  # a fresh policy
            if self.model_config not in CONFIGS:
                raise ValueError(
                    f"gwm_vla: --policy.model_config={self.model_config!r}; known: {sorted(CONFIGS)}"
                )
            self.model = dataclasses.asdict(CONFIGS[self.model_config]())
        if self.model and not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(
                f"n_action_steps={self.n_action_steps} must be in [1, horizon={self.horizon}] "
                "(--policy.n_action_steps)"
            )

    @property
    def horizon(self) -> int:
        if "horizon" not in self.model:
            raise ValueError(
                "gwm_vla: the config has no model: --policy.model_config=NAME builds a fresh one (model.configs), "
                "--policy.path=DIR loads an exported one"
            )
        return int(self.model["horizon"])

    @property
    def state_names(self) -> list[str]:
        """The policy's state names, in the order it was trained on."""
        return list(self.dataset.get("state_names") or [])

    @property
    def views(self) -> list[dict[str, Any]]:
        return list(self.dataset.get("views") or [])

    def validate_features(self) -> None:
        """input_features must hold every input image key of `image_inputs` and a state of
        len(state_input_names); output `action` of the model's action_dim."""
        images = {k for k, f in (self.input_features or {}).items() if f.type is FeatureType.VISUAL}
        missing = sorted({IMAGE_PREFIX + key for key in self.image_inputs.values()} - images)
        if missing:
            raise ValueError(f"gwm_vla: input_features lack the image keys {missing} (have {sorted(images)})")
        state = (self.input_features or {}).get(STATE)
        if state is None or tuple(state.shape) != (len(self.state_input_names),):
            raise ValueError(
                f"gwm_vla: input feature {STATE} is {state}, expected shape ({len(self.state_input_names)},) "
                f"for state_input_names {self.state_input_names}"
            )
        action = (self.output_features or {}).get(ACTION)
        if action is None or tuple(action.shape) != (int(self.model["action_dim"]),):
            raise ValueError(
                f"gwm_vla: output feature {ACTION} is {action}, expected ({self.model['action_dim']},)"
            )

    def set_dataset_feature_metadata(self, dataset_features: dict[str, Any]) -> None:
        """Called by LeRobot's make_policy with the dataset / robot features it drives the policy with: a fresh
        policy is built from them (module docstring); otherwise the names of its observation.state must be the
        policy's state_input_names, in order — never a silent reorder."""
        if not self.dataset:
            self._build_from_dataset(dataset_features)
            return
        names = (dataset_features.get(STATE) or {}).get("names")
        if isinstance(names, dict):  # {"motors": [...]} in some datasets
            names = [n for group in names.values() for n in group]
        if names is not None and list(names) != self.state_input_names:
            missing = [n for n in self.state_input_names if n not in names]
            raise ValueError(
                f"gwm_vla: the robot/dataset {STATE} names {list(names)} do not match the policy's "
                f"state_input_names {self.state_input_names}"
                + (f" (missing: {missing})" if missing else " (same names, another order)")
            )

    def _build_from_dataset(self, features: dict[str, Any]) -> None:
        """A fresh policy's state_dim / action_dim and `dataset` / `image_inputs` / `state_input_names` from LeRobot
        dataset features (meta/info.json's): the layout it is then trained and driven with."""
        from pipeline.sources.lerobot import feature_names, image_keys, image_size

        self.horizon  # noqa: B018 -- raises naming the fix when there is no model
        info = {"features": features}
        for key in (STATE, ACTION):
            if key not in features:
                raise ValueError(
                    f"gwm_vla: the dataset has no {key!r} feature (features: {sorted(features)})"
                )
        cameras, _ = image_keys(info)
        if not cameras:
            raise ValueError(f"gwm_vla: the dataset has no {IMAGE_PREFIX}* image or video feature")
        views: list[dict[str, Any]] = []
        view_names: list[str] = []
        for key in cameras:
            name = key[len(IMAGE_PREFIX) :]
            height, width = image_size(features[key])
            # the default role of `pipeline ingest lerobot` (its --view-roles overrides it there)
            role = "wrist" if "wrist" in name.lower() else "third_person"
            views.append({"name": name, "role": role, "height": height, "width": width})
            view_names.append(name)
        state_names, action_names = list(feature_names(info, STATE)), list(feature_names(info, ACTION))
        self.model = {**self.model, "state_dim": len(state_names), "action_dim": len(action_names)}
        self.dataset = {
            "views": views,
            "state_names": state_names,
            "action_names": action_names,
            "notes": {"orientation": "upright"},
        }
        self.image_inputs = {name: name for name in view_names}
        self.image_orientation = "upright"
        self.state_input_names = list(state_names)

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.optimizer_lr * 0.1,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None  # the current frame only

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None


def input_features_for(
    views: list[dict[str, Any]], image_inputs: dict[str, str], state_input_names: list[str]
) -> dict[str, PolicyFeature]:
    """The LeRobot input features of a policy whose view `name` is fed by image key image_inputs[name]."""
    features = {}
    for view in views:
        key = IMAGE_PREFIX + image_inputs[view["name"]]
        features[key] = PolicyFeature(
            type=FeatureType.VISUAL, shape=(3, int(view["height"]), int(view["width"]))
        )
    features[STATE] = PolicyFeature(type=FeatureType.STATE, shape=(len(state_input_names),))
    return features
