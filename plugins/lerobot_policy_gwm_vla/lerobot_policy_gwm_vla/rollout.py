"""`python -m lerobot_policy_gwm_vla.rollout <lerobot-rollout arguments>`: LeRobot's rollout, after checking
that the robot fits the policy BY NAME.

lerobot-rollout (0.6.1) hands a policy tensors only: the state vector in the order of the robot's
`observation_features` (float `.pos`/`.vel` entries), actions read back in the order of its `action_features`,
and it compares nothing but camera keys (rollout/context.py). A robot whose motors are named or ordered
otherwise than the policy's training data would be driven silently wrong. This entry point builds the robot
from the same arguments (without connecting), compares its state names, action names and camera keys with the
policy's, and exits naming every mismatch before anything moves; then it runs lerobot's rollout unchanged.
Plain `lerobot-rollout --policy.path=DIR` works too, checking the state width and the camera keys only.
"""

# no `from __future__ import annotations`: lerobot's parser.wrap reads the real annotation of `checked`

import sys
from typing import Any

from common.contract import IMAGE_PREFIX

from .configuration_gwm_vla import GwmVlaConfig


def robot_layout(robot: Any) -> tuple[list[str], list[str], list[str]]:
    """(state names, action names, camera keys) as lerobot's rollout builds them from the robot's features."""
    features = robot.observation_features
    state = [k for k, v in features.items() if v is float and k.endswith((".pos", ".vel"))]
    cameras = [k for k, v in features.items() if isinstance(v, tuple)]
    return state, list(robot.action_features), cameras


def robot_mismatches(policy: GwmVlaConfig, robot: Any, rename_map: dict[str, str] | None = None) -> list[str]:
    """Every way the robot's names differ from the policy's; [] when it fits."""
    state, actions, cameras = robot_layout(robot)
    problems = []
    if state != list(policy.state_input_names):
        problems.append(f"robot state {state} != policy state_input_names {list(policy.state_input_names)}")
    policy_actions = list(policy.dataset.get("action_names") or [])
    if policy_actions and actions != policy_actions:
        problems.append(f"robot action keys {actions} != policy action_names {policy_actions}")
    keys = {(rename_map or {}).get(f"{IMAGE_PREFIX}{c}", f"{IMAGE_PREFIX}{c}") for c in cameras}
    needed = {f"{IMAGE_PREFIX}{k}" for k in policy.image_inputs.values()}
    if keys != needed:
        problems.append(f"robot cameras {sorted(keys)} != policy image inputs {sorted(needed)}")
    return problems


def main() -> None:
    from lerobot.configs import parser
    from lerobot.robots.utils import make_robot_from_config
    from lerobot.rollout.configs import RolloutConfig
    from lerobot.scripts.lerobot_rollout import rollout
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()

    @parser.wrap()
    def checked(cfg: RolloutConfig) -> None:
        if isinstance(cfg.policy, GwmVlaConfig):
            problems = robot_mismatches(cfg.policy, make_robot_from_config(cfg.robot), cfg.rename_map)
            if problems:
                sys.exit("error: the robot does not fit the policy:\n  " + "\n  ".join(problems))
            fps = cfg.policy.dataset.get("fps")
            if fps and abs(float(fps) - cfg.fps) > 1e-6:
                print(
                    f"warning: --fps={cfg.fps} but the policy was trained on {fps} fps data", file=sys.stderr
                )
        rollout(cfg)

    checked()


if __name__ == "__main__":
    main()
