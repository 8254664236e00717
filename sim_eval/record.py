"""`--record DIR`: rollouts saved as raw robosuite/LIBERO demos (the format `pipeline ingest robosuite` reads).

One HDF5 file per task, `DIR/<suite>/<task name>_demo.hdf5`, laid out as LIBERO's collect_demonstration
script writes it: `data` attrs `date`, `time`, `repository_version`, `env` (the LIBERO problem class),
`env_info` (JSON: env_name, robots, controller_configs, control_freq, bddl_file, LIBERO suite/task),
`problem_info` (JSON with `language_instruction`), `bddl_file_name`, `bddl_file_content`,
`macros_image_convention`; groups `data/demo_i` with `states` [T, S] (flattened MuJoCo state before
`actions[k]`) and `actions` [T, 7], attrs `model_file` (model XML), `init_state`, `trial`, `success`,
`condition`, `num_samples`. Settle steps are part of the demo (their action is the settle action); a successful demo ends with its
successful state paired with a hold action (zero motion, same gripper), so its last state meets the goal.
Perturbations that edit the MuJoCo model at run time (camera, light, background) are not in `model_file`.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sim_eval.libero_env import task_info


def env_info_for(suite: str, task_id: int) -> dict[str, Any]:
    import robosuite

    info = task_info(suite, task_id)
    return {
        "env_name": _problem_name(info.bddl_file),
        "robots": ["Panda"],
        "controller_configs": robosuite.load_controller_config(default_controller="OSC_POSE"),
        "control_freq": 20,
        "bddl_file": info.bddl_file,
        "libero": {"suite": suite, "task_id": task_id, "task_name": info.name},
    }


def _problem_name(bddl_file: str) -> str:
    from libero.libero.envs import bddl_utils

    return bddl_utils.get_problem_info(bddl_file)["problem_name"]


class DemoRecorder:
    """Appends episodes to per-task raw demo files."""

    def __init__(self, root: Path, success_only: bool = True):
        self.root = Path(root)
        self.success_only = success_only

    def path_for(self, suite: str, task_name: str) -> Path:
        return self.root / suite / f"{task_name}_demo.hdf5"

    def add(
        self, result: dict[str, Any], states: list[np.ndarray], actions: list[np.ndarray], model_xml: str
    ) -> Path | None:
        if self.success_only and not result["success"]:
            return None
        if not states or len(states) != len(actions):
            raise ValueError(
                f"record: {len(states)} states vs {len(actions)} actions for trial {result['trial']}"
            )
        info = task_info(result["suite"], result["task_id"])
        path = self.path_for(result["suite"], info.name)
        path.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(path, "a") as f:
            data = f.require_group("data")
            if "env_info" not in data.attrs:
                self._write_header(data, result["suite"], result["task_id"])
            index = 1 + max([int(k.split("_")[1]) for k in data if k.startswith("demo_")], default=0)
            demo = data.create_group(f"demo_{index}")
            demo.create_dataset("states", data=np.stack(states).astype(np.float64))  # [T, S]
            demo.create_dataset("actions", data=np.stack(actions).astype(np.float64))  # [T, 7]
            demo.attrs["model_file"] = model_xml
            demo.attrs["init_state"] = states[0]
            demo.attrs["num_samples"] = len(actions)
            demo.attrs["trial"] = int(result["trial"])
            demo.attrs["success"] = bool(result["success"])
            demo.attrs["condition"] = result["condition"]
            data.attrs["total"] = int(data.attrs.get("total", 0)) + len(actions)
        return path

    def _write_header(self, data: h5py.Group, suite: str, task_id: int) -> None:
        import robosuite

        info = task_info(suite, task_id)
        env_info = env_info_for(suite, task_id)
        now = datetime.datetime.now()
        data.attrs["date"] = f"{now.month}-{now.day}-{now.year}"
        data.attrs["time"] = f"{now.hour}:{now.minute}:{now.second}"
        data.attrs["repository_version"] = robosuite.__version__
        data.attrs["env"] = env_info["env_name"]
        data.attrs["env_info"] = json.dumps(env_info)
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": env_info["env_name"],
                "language_instruction": info.language,
                "task_name": info.name,
            }
        )
        data.attrs["bddl_file_name"] = info.bddl_file
        data.attrs["bddl_file_content"] = Path(info.bddl_file).read_text()
        data.attrs["macros_image_convention"] = "opengl"
