"""Write the LeRobot files of an exported policy folder (`python -m train.export ... --format lerobot`).

Next to the project's own model.safetensors / config.json / stats.json (model.policy_dir), the folder gets a
LeRobot config.json (`"type": "gwm_vla"`; it keeps the project's "model", "dataset", "source", "step" and
"recipe" entries, so model.gwm_vla.load_policy still reads it) and the processor files
policy_preprocessor.json / policy_postprocessor.json with their safetensors state.

`inputs` says what the policy will be fed:
    dataset   the training data's own layout: image keys = view names, state = the dataset's state names, frames
              turned as the dataset's notes.orientation (a robot recorded by LeRobot and ingested with
              `pipeline ingest lerobot`: its camera keys and motor names)
    libero    LeRobot's LIBERO env after its LiberoProcessorStep (lerobot-eval --env.type=libero):
              observation.images.image (agentview) -> the third_person view, .image2 -> the wrist view, frames
              rotated 180 degrees, state [eef_pos 3, axis-angle 3, gripper qpos 2]; the policy's state names must
              be among those (a policy trained with joint positions cannot be fed by that env)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.sources.libero import STATE_NAMES

from .configuration_gwm_vla import ACTION, GwmVlaConfig, input_features_for
from .processor_gwm_vla import make_gwm_vla_pre_post_processors

INPUTS = ("dataset", "libero")
# lerobot/envs/libero.py camera_name_mapping and processor/env_processor.py LiberoProcessorStep
LEROBOT_LIBERO_IMAGES = {"third_person": "image", "wrist": "image2"}
LEROBOT_LIBERO_STATE = STATE_NAMES["ee_pos"] + STATE_NAMES["ee_ori"] + STATE_NAMES["gripper_states"]


def input_layout(dataset: dict[str, Any], inputs: str) -> tuple[dict[str, str], str, list[str]]:
    """(view name -> input image key, input orientation, input state names) of an `inputs` preset."""
    views = dataset.get("views") or []
    if inputs == "dataset":
        orientation = str((dataset.get("notes") or {}).get("orientation", "upright"))
        return {v["name"]: v["name"] for v in views}, orientation, list(dataset.get("state_names") or [])
    if inputs == "libero":
        roles = [v.get("role") for v in views]
        if sorted(roles) != sorted(set(roles)) or not set(roles) <= set(LEROBOT_LIBERO_IMAGES):
            raise ValueError(
                f"--lerobot-inputs libero feeds one third_person and one wrist view; the policy's views have roles {roles}"
            )
        return (
            {v["name"]: LEROBOT_LIBERO_IMAGES[v["role"]] for v in views},
            "rotate180",
            list(LEROBOT_LIBERO_STATE),
        )
    raise ValueError(f"lerobot inputs {inputs!r}; expected one of {INPUTS}")


def write_lerobot_files(
    out_dir: str | Path,
    native_config: dict[str, Any],
    stats: dict[str, Any],
    inputs: str = "dataset",
    n_action_steps: int = 5,
    seed: int | None = None,
    device: str = "cpu",
) -> GwmVlaConfig:
    """config.json (LeRobot) + processor files into `out_dir`, which already holds model.safetensors."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    dataset = native_config.get("dataset")
    if not dataset or not dataset.get("views") or not dataset.get("state_names"):
        raise ValueError(
            "the checkpoint records no dataset spec (views, state_names): a LeRobot policy needs the observation "
            "layout it was trained on (checkpoints written by train/pretrain.py record it)"
        )
    image_inputs, orientation, state_inputs = input_layout(dataset, inputs)
    model = native_config["model"]
    config = GwmVlaConfig(
        model=model,
        dataset=dataset,
        image_inputs=image_inputs,
        image_orientation=orientation,
        state_input_names=state_inputs,
        n_action_steps=n_action_steps,
        seed=seed,
        source=native_config.get("source"),
        step=native_config.get("step"),
        recipe=native_config.get("recipe"),
        device=device,
        input_features=input_features_for(dataset["views"], image_inputs, state_inputs),
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(int(model["action_dim"]),))},
    )
    config.validate_features()
    pre, post = make_gwm_vla_pre_post_processors(config, stats)  # raises when the state names do not fit
    out = Path(out_dir)
    config._save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return config
