"""Encoder pretraining: `[torchrun --nproc_per_node=N] train/pretrain_encoder.py --config <recipe> [--a.b=value ...]`

Trains VGGT-Omega (aggregator + camera head + dense head; default: the embedded size) with VGGT's camera and
depth losses on the views, simulator depth and stored cameras of dataset shards, and writes
<out_dir>/encoder.safetensors in the official VGGT-Omega key layout (`pipeline cache-vggt --checkpoint` and
`pipeline probe --checkpoint` load it strictly). Rerunning the same command resumes it.
... --print-config    prints the resolved config as JSON and exits
"""

import sys
from pathlib import Path

if __name__ == "__main__":  # run as a script: import the package `train`, not this folder's modules
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    sys.path.insert(0, str(here.parent))

import json

from common.exitcodes import BAD_INPUT, BUSY, FAILED, OK
from train.cli import flat_fields, override_text
from train.encoder_recipes import ENCODER_RECIPES, EncoderTrainConfig, get_encoder_recipe
from train.overrides import ConfigError, apply_overrides, to_dict

DEFAULT_RECIPE = "encoder_debug"


def parse_config(argv: list[str]) -> tuple[EncoderTrainConfig, bool]:
    """(resolved config, print-only flag) from `--config NAME` + overrides."""
    argv = list(argv)
    name, print_only = DEFAULT_RECIPE, "--print-config" in argv
    if print_only:
        argv.remove("--print-config")
    for i, item in enumerate(argv):
        if item == "--config" or item.startswith("--config="):
            name = item.partition("=")[2] if "=" in item else (argv[i + 1] if i + 1 < len(argv) else "")
            del argv[i : i + (1 if "=" in item else 2)]
            break
    if name not in ENCODER_RECIPES:
        raise ConfigError(f"--config {name!r}: unknown recipe; known: {', '.join(sorted(ENCODER_RECIPES))}")
    return apply_overrides(get_encoder_recipe(name), argv), print_only


def usage(argv: list[str]) -> str:
    """--help: how to call, the recipes, and every field of the chosen recipe with its value."""
    try:
        cfg, _ = parse_config([a for a in argv if a not in ("-h", "--help")])
    except (ConfigError, KeyError):
        cfg = get_encoder_recipe(DEFAULT_RECIPE)
    lines = [(__doc__ or "").strip(), "", f"recipes (--config NAME, default {DEFAULT_RECIPE}):"]
    for name, factory in sorted(ENCODER_RECIPES.items()):
        lines.append(f"  {name:<24}{(factory.__doc__ or '').strip().splitlines()[0]}")
    lines += [
        "",
        f"fields of --config {cfg.name} (override any with --section.field=value; booleans true/false, "
        "None for none, tuples as --section.field v1 v2):",
    ]
    lines += [f"  {override_text(key, value)}" for key, value in flat_fields(to_dict(cfg))]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "-h" in argv or "--help" in argv:
        print(usage(list(argv)))
        return OK
    try:
        cfg, print_only = parse_config(argv)
    except (ConfigError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    if print_only:
        print(json.dumps(to_dict(cfg), indent=1))
        return OK
    from train.checkpoint import CheckpointError, RunLockError
    from train.data import DataError
    from train.encoder_trainer import run
    from train.trainer import NonFiniteLossError

    try:
        result = run(cfg)
    except (DataError, CheckpointError) as e:  # the data or checkpoint given is wrong
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return BAD_INPUT
    except RunLockError as e:  # another run writes this out_dir
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return BUSY
    except NonFiniteLossError as e:  # ran and diverged
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return FAILED
    return OK if result["stopped"] in ("done", "max_steps_per_run", "signal", "launcher_gone") else FAILED


if __name__ == "__main__":
    sys.exit(main())
