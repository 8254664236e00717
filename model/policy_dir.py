"""The exported policy folder (written by `python -m train.export`): one home for its file names and its
reader, shared by `model.gwm_vla.load_policy` (what sim_eval deploys), `train.export` and `init_from`.

    model.safetensors   every weight in full, incl. the normaliser's buffers
    config.json         {"model": GWMVLAConfig fields, "source", "step", "recipe", "dataset": spec}
    stats.json          the dataset statistics the normaliser was built from

`train.export --format lerobot` adds LeRobot's processor files and writes config.json as a LeRobot config that
keeps these entries (plugins/lerobot_policy_gwm_vla), so this reader reads that folder unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

WEIGHTS, CONFIG, STATS = "model.safetensors", "config.json", "stats.json"
POLICY_FILES = (WEIGHTS, CONFIG, STATS)


def is_policy_dir(path: str | Path) -> bool:
    return (Path(path) / WEIGHTS).is_file()


def read_policy_dir(policy_dir: str | Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(config.json, its "model" entry, stats.json) of an exported policy folder; FileNotFoundError naming the
    missing file, KeyError when config.json has no "model" entry."""
    policy_dir = Path(policy_dir)
    for name in POLICY_FILES:
        if not (policy_dir / name).is_file():
            raise FileNotFoundError(f"{policy_dir}: no {name} (not an exported policy dir)")
    config = json.loads((policy_dir / CONFIG).read_text())
    if "model" not in config:
        raise KeyError(f"{policy_dir / CONFIG}: no 'model' entry (keys: {sorted(config)})")
    return config, config["model"], json.loads((policy_dir / STATS).read_text())
