"""Command line shared by train/pretrain.py and train/finetune.py:

[torchrun --nproc_per_node=N] train/pretrain.py --config <recipe> [--section.field=value ...]
... --print-config    prints the resolved config as JSON and exits
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from collections.abc import Callable, Mapping
from typing import Annotated, Any

import tyro

from common.exitcodes import BAD_INPUT, BUSY, FAILED, OK
from common.typed_cli import choice, parse_known
from train.overrides import ConfigError, apply_overrides, to_dict
from train.recipes import RECIPES

Recipes = Mapping[str, Callable[[], Any]]


def launch_options(recipes: Recipes, default_recipe: str) -> type:
    """The launcher's own options, parsed by tyro before the rest of the command line overrides the chosen
    recipe's fields: `--config NAME` (one of `recipes`), `--print-config`, `--help` / `-h`."""
    return dataclasses.make_dataclass(
        "LaunchOptions",
        [
            ("config", choice(sorted(recipes), "recipe"), dataclasses.field(default=default_recipe)),
            ("print_config", bool, dataclasses.field(default=False)),
            ("help", Annotated[bool, tyro.conf.arg(aliases=("-h",))], dataclasses.field(default=False)),
        ],
    )


def parse_command(argv: list[str], recipes: Recipes, default_recipe: str) -> tuple[Any, Any]:
    """(launcher options, resolved config) of a command line: tyro parses `--config`, `--print-config` and
    `--help` (common/typed_cli.parse_known), the other items override the recipe's fields (train/overrides.py).
    For `--help` the config is the recipe with whichever overrides parse (the help shows what would run)."""
    launch, rest = parse_known(launch_options(recipes, default_recipe), argv, quiet=True)
    recipe = recipes[launch.config]()
    if launch.help:
        try:
            return launch, apply_overrides(recipe, rest)
        except ConfigError:
            return launch, recipe
    return launch, apply_overrides(recipe, rest)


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


def usage(doc: str, recipes: Recipes, default_recipe: str, cfg: Any) -> str:
    """--help: how to call, the recipes, and every field of the chosen recipe with its value."""
    lines = [doc.strip(), "", f"recipes (--config NAME, default {default_recipe}):"]
    for name, factory in sorted(recipes.items()):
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
    try:
        launch, cfg = parse_command(list(argv), RECIPES, default_recipe)
        if launch.help:
            print(usage(__doc__ or "", RECIPES, default_recipe, cfg))
            return OK
        if require_init and cfg.checkpoint.init_from is None and cfg.checkpoint.resume in ("none", "auto"):
            raise ConfigError("fine-tuning needs --checkpoint.init_from=<pretrain checkpoint dir>")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    if launch.print_config:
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
