"""Parameter counts per module of a named model config, built on the meta device (no memory, no weights).

python -m model.summary paper
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Annotated, Literal

import torch
import tyro
from torch import nn

from model.configs import CONFIGS, get_config
from model.gwm_vla import GWMVLA


def numel(module: nn.Module | nn.Parameter) -> int:
    """Parameters of a module (shared tensors counted once) or of one parameter."""
    if isinstance(module, nn.Parameter):
        return module.numel()
    return sum(p.numel() for p in module.parameters())


def build_on_meta(name: str) -> GWMVLA:
    """The model of config `name` with every tensor on the meta device."""
    with torch.device("meta"):
        return GWMVLA(get_config(name))


def parameter_counts(model: GWMVLA) -> dict[str, int]:
    """Counts per module, in print order; "vlm" = Qwen3-VL backbone, "vlm.queries" = the latent queries."""
    backbone = model.vlm.backbone
    return {
        "vlm": numel(backbone),
        "vlm.vision": numel(backbone.visual),
        "vlm.language_model": numel(backbone.language_model),
        "vlm.queries": numel(model.vlm.queries),
        "world_model": numel(model.world_model),
        "action_head": numel(model.action_head),
        "total": numel(model),
    }


@dataclasses.dataclass
class SummaryOptions:
    """Parameter counts of a named model config (built on the meta device: no memory, no weights)."""

    config: Annotated[Literal[tuple(sorted(CONFIGS))], tyro.conf.Positional]  # type: ignore[valid-type]
    """named model config"""


def main(argv: list[str] | None = None) -> None:
    from common.typed_cli import parse

    args = parse(SummaryOptions, sys.argv[1:] if argv is None else argv, prog="python -m model.summary")
    model = build_on_meta(args.config)
    cfg = model.cfg
    print(
        f"config {args.config}: T={cfg.horizon} K={cfg.queries_per_step} conditioning={cfg.conditioning} "
        f"P={cfg.world_model.num_patches} D={cfg.world_model.token_dim} dtype={cfg.dtype}"
    )
    for key, count in parameter_counts(model).items():
        print(f"{key:<22}{count:>16,}  ({count / 1e9:.3f} B)")


if __name__ == "__main__":
    main()
