"""`--field.sub=value` command-line overrides over the nested typed training dataclasses, parsed by the
project's one CLI library (common/typed_cli.py: tyro). Booleans take true/false, `X | None` takes None,
tuples take one value per element (`--optim.betas 0.9 0.95`). Every dataclass is rebuilt by the parser, so
its `__post_init__` validation runs on the final values.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

from common.typed_cli import CliError, parse
from model.configs import config_from_dict

ConfigError = CliError  # a bad override: unknown field, unparsable value or failed validation


def apply_overrides[T](cfg: T, argv: Sequence[str]) -> T:
    """Apply `--a.b=value` (or `--a.b value ...`) items to a copy of `cfg`; returns the validated copy."""
    return parse(type(cfg), argv, default=copy.deepcopy(cfg), quiet=True, style="config")


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-friendly nested dict of a dataclass config (tuples become lists)."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type, values: dict[str, Any]) -> Any:
    """Rebuild a nested dataclass from `to_dict` output (model.configs.config_from_dict, which also rebuilds
    the model configs of checkpoints); unknown fields raise ConfigError."""
    try:
        return config_from_dict(cls, values)
    except ValueError as e:
        raise ConfigError(str(e)) from e
