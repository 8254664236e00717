"""Export a training checkpoint as a consolidated policy directory that sim_eval and deployment load:

    policy/model.safetensors   every weight in full (no shards), incl. the normaliser's buffers
    policy/config.json         {"model": GWMVLAConfig fields, "source": checkpoint, "step": ..., "recipe": ...,
                                "dataset": the training data's dataset.json `spec` (views with name/role/
                                resolution, state_names, action_names, notes incl. orientation)}
    policy/stats.json          the dataset statistics the normaliser was built from

    python -m train.export outputs/debug/checkpoints/latest --out outputs/debug/policy
Runs in one process (DCP reshards the saved shards into full tensors); `load_policy(dir)` reads it back.
`dataset` is the observation layout the policy was trained on (sim_eval builds its observations from it);
checkpoints written before it was recorded export without the key.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated

import tyro
from safetensors.torch import save_model

from common.exitcodes import BAD_INPUT, OK
from common.typed_cli import parse
from model.configs import GWMVLAConfig
from model.policy_dir import CONFIG, STATS, WEIGHTS
from train.checkpoint import Checkpointer, CheckpointError, load_model_weights, read_meta
from train.overrides import from_dict
from train.trainer import ModelFactory, gwm_vla_factory


def resolve_checkpoint(path: str | Path) -> Path:
    """A step dir, a checkpoints/ dir (its `latest`), or `.../checkpoints/latest`."""
    path = Path(path)
    if path.name == "latest" and path.is_file():
        path = path.parent
    if (path / "latest").is_file():
        found = Checkpointer(path).latest()
        if found is None:
            raise CheckpointError(f"{path}: no complete checkpoint")
        return found
    read_meta(path)
    return path


def export_policy(
    checkpoint: str | Path, out_dir: str | Path, model_factory: ModelFactory | None = None
) -> Path:
    """Write model.safetensors + config.json + stats.json of `checkpoint` into `out_dir`."""
    ckpt = resolve_checkpoint(checkpoint)
    meta = read_meta(ckpt)
    model_cfg = from_dict(GWMVLAConfig, meta["config"]["model"])
    model = (model_factory or gwm_vla_factory)(model_cfg, meta["stats"])
    load_model_weights(ckpt, model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_model(model, str(out / WEIGHTS))
    config = {
        "model": meta["config"]["model"],
        "source": str(ckpt),
        "step": meta["step"],
        "recipe": meta["config"]["name"],
    }
    if meta.get("dataset"):
        config["dataset"] = meta["dataset"]
    (out / CONFIG).write_text(json.dumps(config, indent=1))
    (out / STATS).write_text(json.dumps(meta["stats"], indent=1))
    return out


@dataclasses.dataclass
class ExportOptions:
    """Export a training checkpoint as a safetensors policy."""

    checkpoint: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="CHECKPOINT")]
    """step dir, checkpoints/ dir or checkpoints/latest"""
    out: str
    """output policy directory"""


def main(argv: list[str] | None = None) -> int:
    args = parse(ExportOptions, sys.argv[1:] if argv is None else argv, prog="python -m train.export")
    try:
        out = export_policy(args.checkpoint, args.out)
    except (CheckpointError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    print(f"wrote {out}/{WEIGHTS}, {CONFIG}, {STATS}")
    return OK


if __name__ == "__main__":
    sys.exit(main())
