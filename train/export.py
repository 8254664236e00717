"""Export a training checkpoint as a consolidated policy directory that sim_eval and deployment load:

    policy/model.safetensors   every weight in full (no shards), incl. the normaliser's buffers
    policy/config.json         {"model": GWMVLAConfig fields, "source": checkpoint, "step": ..., "recipe": ...,
                                "dataset": the training data's dataset.json `spec` (views with name/role/
                                resolution, state_names, action_names, notes incl. orientation)}
    policy/stats.json          the dataset statistics the normaliser was built from

    python -m train.export outputs/debug/checkpoints/latest --out outputs/debug/policy
    python -m train.export CKPT --out DIR --format lerobot [--lerobot-inputs dataset|libero]

`--format lerobot` adds the LeRobot policy files to the same folder (plugins/lerobot_policy_gwm_vla: a
config.json of type "gwm_vla" that keeps the entries above, policy_preprocessor.json / policy_postprocessor.json
and their safetensors state), so `lerobot-eval --policy.path=DIR` / `lerobot-rollout --policy.path=DIR` and
`load_policy(DIR)` read one folder.
Runs in one process (DCP reshards the saved shards into full tensors); `load_policy(dir)` reads it back.
The folder appears whole or not at all: everything is written into a temporary sibling (the LeRobot config and
processors first, so a bad option is refused before the weights are built) and renamed into place; a previous
export there is replaced, a folder holding anything else is refused.
`dataset` is the observation layout the policy was trained on (sim_eval builds its observations from it);
checkpoints written before it was recorded export without the key.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
from safetensors.torch import save_model

from common.exitcodes import BAD_INPUT, OK
from common.typed_cli import POSITIVE_INT, check_ranges, parse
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
    checkpoint: str | Path,
    out_dir: str | Path,
    model_factory: ModelFactory | None = None,
    lerobot: dict[str, Any] | None = None,
) -> Path:
    """Write model.safetensors + config.json + stats.json of `checkpoint` into `out_dir`; with `lerobot`
    (keyword arguments of lerobot_policy_gwm_vla.export.write_lerobot_files) the LeRobot files too."""
    ckpt = resolve_checkpoint(checkpoint)
    meta = read_meta(ckpt)
    out = Path(out_dir)
    check_replaceable(out)
    config = {
        "model": meta["config"]["model"],
        "source": str(ckpt),
        "step": meta["step"],
        "recipe": meta["config"]["name"],
    }
    if meta.get("dataset"):
        config["dataset"] = meta["dataset"]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        if lerobot is not None:  # first: it checks the options and the dataset spec
            from lerobot_policy_gwm_vla.export import write_lerobot_files

            write_lerobot_files(
                tmp, config, meta["stats"], **lerobot
            )  # its config.json keeps `config`'s entries
        else:
            (tmp / CONFIG).write_text(json.dumps(config, indent=1))
        (tmp / STATS).write_text(json.dumps(meta["stats"], indent=1))
        model_cfg = from_dict(GWMVLAConfig, meta["config"]["model"])
        model = (model_factory or gwm_vla_factory)(model_cfg, meta["stats"])
        load_model_weights(ckpt, model)
        save_model(model, str(tmp / WEIGHTS))
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def check_replaceable(out: Path) -> None:
    """`out` is absent, or a folder of an earlier export (only files an export writes): it will be replaced."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    foreign = sorted(
        p.name for p in out.iterdir() if p.name not in (WEIGHTS, CONFIG, STATS) and not is_processor_file(p)
    )
    if foreign:
        raise ValueError(f"--out {out}: holds {foreign[:5]}, not an exported policy; refusing to replace it")


def is_processor_file(path: Path) -> bool:
    """A LeRobot processor file of `--format lerobot` (policy_{pre,post}processor*.json / .safetensors)."""
    return path.is_file() and path.name.startswith(("policy_preprocessor", "policy_postprocessor"))


def replace_dir(tmp: Path, out: Path) -> None:
    """Rename `tmp` to `out`; an earlier `out` is renamed aside first and removed after, so a reader sees the old
    export or the new one."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old)


@dataclasses.dataclass
class ExportOptions:
    """Export a training checkpoint as a safetensors policy."""

    checkpoint: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="CHECKPOINT")]
    """step dir, checkpoints/ dir or checkpoints/latest"""
    out: str
    """output policy directory"""
    format: Literal["native", "lerobot"] = "native"
    """native: the project's files; lerobot: also LeRobot's config and processor files (lerobot-eval/rollout)"""
    lerobot_inputs: Literal["dataset", "libero"] = "dataset"
    """--format lerobot: what feeds the policy — dataset: the training data's own camera keys and state names
    (a LeRobot robot whose recordings were ingested); libero: LeRobot's LIBERO env (lerobot-eval)"""
    n_action_steps: POSITIVE_INT = 5
    """--format lerobot: actions executed per predicted chunk (select_action's queue)"""
    seed: int | None = None
    """--format lerobot: sampling-noise seed set at every reset (default: torch's global RNG)"""

    def __post_init__(self) -> None:
        check_ranges(self)


def main(argv: list[str] | None = None) -> int:
    args = parse(ExportOptions, sys.argv[1:] if argv is None else argv, prog="python -m train.export")
    try:
        lerobot = None
        if args.format == "lerobot":
            lerobot = {
                "inputs": args.lerobot_inputs,
                "n_action_steps": args.n_action_steps,
                "seed": args.seed,
            }
        out = export_policy(args.checkpoint, args.out, lerobot=lerobot)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    extra = ", LeRobot config + processors" if args.format == "lerobot" else ""
    print(f"wrote {out}/{WEIGHTS}, {CONFIG}, {STATS}{extra}")
    return OK


if __name__ == "__main__":
    sys.exit(main())
