"""Command line shared by train/pretrain.py and train/finetune.py:

[torchrun --nproc_per_node=N] train/pretrain.py --config <recipe> [--section.field=value ...]
... --print-config    prints the resolved config as JSON and exits
"""

from __future__ import annotations

import json
import shlex
import sys

from common.exitcodes import BAD_INPUT, BUSY, FAILED, OK
from train.overrides import ConfigError, apply_overrides, to_dict
from train.recipes import RECIPES, TrainConfig, get_recipe


def parse_config(argv: list[str], default_recipe: str) -> tuple[TrainConfig, bool]:
    """(resolved config, print-only flag) from `--config NAME` + overrides."""
    argv = list(argv)
    name, print_only = default_recipe, False
    if "--print-config" in argv:
        argv.remove("--print-config")
        print_only = True
    for i, item in enumerate(argv):
        if item == "--config" or item.startswith("--config="):
            name = item.partition("=")[2] if "=" in item else (argv[i + 1] if i + 1 < len(argv) else "")
            del argv[i : i + (1 if "=" in item else 2)]
            break
    if name not in RECIPES:
        raise ConfigError(f"--config {name!r}: unknown recipe; known: {', '.join(sorted(RECIPES))}")
    return apply_overrides(get_recipe(name), argv), print_only


def flat_fields(values: dict, prefix: str = "") -> list[tuple[str, object]]:
    """("a.b", value) for every leaf of a `to_dict` config."""
    out = []
    for key, value in values.items():
        if isinstance(value, dict):
            out += flat_fields(value, f"{prefix}{key}.")
        else:
            out.append((f"{prefix}{key}", value))
    return out


def override_text(key: str, value: object) -> str:
    """One field as the command line writes it (common/typed_cli.py): `--a.b=v`, true/false, None, and
    `--a.b v1 v2` for tuples (`--a.b` alone for an empty one)."""
    if isinstance(value, list | tuple):
        return " ".join([f"--{key}", *(shlex.quote(scalar_text(v)) for v in value)])
    return f"--{key}={shlex.quote(scalar_text(value))}"


def scalar_text(value: object) -> str:
    if value is None:
        return "None"
    if isinstance(value, bool):
        return "true" if value else "false"
    return value if isinstance(value, str) else json.dumps(value)


def usage(argv: list[str], default_recipe: str) -> str:
    """--help: how to call, the recipes, and every field of the chosen recipe with its value."""
    rest = [a for a in argv if a not in ("-h", "--help")]
    try:
        cfg, _ = parse_config(rest, default_recipe)
    except (ConfigError, KeyError):
        cfg = get_recipe(default_recipe)
    lines = [(__doc__ or "").strip(), "", f"recipes (--config NAME, default {default_recipe}):"]
    for name, factory in sorted(RECIPES.items()):
        lines.append(f"  {name:<24}{(factory.__doc__ or '').strip().splitlines()[0]}")
    lines += [
        "",
        f"fields of --config {cfg.name} (override any with --section.field=value; booleans true/false, "
        "None for none, tuples as --section.field v1 v2):",
    ]
    lines += [f"  {override_text(key, value)}" for key, value in flat_fields(to_dict(cfg))]
    return "\n".join(lines)


def main(argv: list[str] | None, default_recipe: str, require_init: bool = False) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "-h" in argv or "--help" in argv:
        print(usage(list(argv), default_recipe))
        return OK
    try:
        cfg, print_only = parse_config(argv, default_recipe)
        if require_init and cfg.checkpoint.init_from is None and cfg.checkpoint.resume in ("none", "auto"):
            raise ConfigError("fine-tuning needs --checkpoint.init_from=<pretrain checkpoint dir>")
    except (ConfigError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    if print_only:
        print(json.dumps(to_dict(cfg), indent=1))
        return OK
    from train.checkpoint import CheckpointError, RunLockError
    from train.data import DataError
    from train.trainer import NonFiniteLossError, run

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
