"""Parity check against an official-output fixture folder.

    python -m model.vggt_omega.parity FIXTURE_DIR [--tol 1e-4] [--device cpu]

The folder holds `config.json` (hyper-parameters, see `AggregatorConfig.from_fixture_config`),
`weights.safetensors` (keys `aggregator.*`), `inputs.safetensors` (`images` [B, S, 3, H, W] in [0, 1]) and
`outputs.safetensors` (`layer_<i>` [B, S, 17+P, 2D] for every returned layer, optional `patch_start_idx`).
The model is rebuilt from the config, loaded strictly and run in float32 with autocast off; the max abs
error of every returned layer is printed. Exit status: 0 all within tol, 1 above tol, 2 the fixture and the
model do not fit together (keys, shapes, layers).
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
from pathlib import Path
from typing import Annotated

import torch
import tyro
from safetensors.torch import load_file
from torch import Tensor

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.checkpoint import load_aggregator
from model.vggt_omega.config import AggregatorConfig

DEFAULT_TOL = 1e-4
_LAYER_KEY = re.compile(r"layer_(\d+)")


class FixtureMismatch(ValueError):
    """The fixture cannot be compared with the model (missing file, layer or shape)."""


def load_fixture(
    fixture_dir: str | Path, device: str = "cpu"
) -> tuple[Aggregator, Tensor, dict[str, Tensor]]:
    """-> (strictly loaded model, images [B, S, 3, H, W], outputs dict) for a fixture folder."""
    root = Path(fixture_dir)
    for name in ("config.json", "weights.safetensors", "inputs.safetensors", "outputs.safetensors"):
        if not (root / name).is_file():
            raise FixtureMismatch(f"{root}: missing {name}")
    config = AggregatorConfig.from_fixture_config(json.loads((root / "config.json").read_text()))
    model = load_aggregator(root / "weights.safetensors", config, device=device)
    inputs = load_file(str(root / "inputs.safetensors"))
    if "images" not in inputs:
        raise FixtureMismatch(f"{root / 'inputs.safetensors'}: no 'images' tensor (keys: {sorted(inputs)})")
    outputs = load_file(str(root / "outputs.safetensors"))
    return model, inputs["images"].to(device), outputs


def run_parity(fixture_dir: str | Path, device: str = "cpu") -> dict[int, float]:
    """Max abs error per returned layer (float32, autocast off); raises FixtureMismatch on structure."""
    model, images, outputs = load_fixture(fixture_dir, device)
    expected = {int(m.group(1)): t for k, t in outputs.items() if (m := _LAYER_KEY.fullmatch(k))}
    if not expected:
        raise FixtureMismatch(
            f"{fixture_dir}: outputs.safetensors has no layer_<i> tensors ({sorted(outputs)})"
        )
    if "patch_start_idx" in outputs and int(outputs["patch_start_idx"]) != model.patch_token_start:
        raise FixtureMismatch(
            f"patch_start_idx {int(outputs['patch_start_idx'])} != model patch_token_start {model.patch_token_start}"
        )
    with torch.autocast(device_type=images.device.type, enabled=False), torch.no_grad():
        produced = model(images.float())  # default = the configured cached layers
    returned = {i for i, t in enumerate(produced) if t is not None}
    if returned != set(expected):
        raise FixtureMismatch(f"model returns layers {sorted(returned)}, fixture has {sorted(expected)}")
    errors = {}
    for index in sorted(expected):
        ours, ref = produced[index], expected[index].to(images.device)
        if ours is None or ours.shape != ref.shape:
            got = None if ours is None else tuple(ours.shape)
            raise FixtureMismatch(f"layer_{index}: model shape {got} vs fixture {tuple(ref.shape)}")
        errors[index] = (ours.float() - ref.float()).abs().max().item()
    return errors


@dataclasses.dataclass
class ParityOptions:
    """Compare our VGGT-Omega aggregator with a parity fixture's recorded outputs, layer by layer."""

    fixture_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="FIXTURE_DIR")]
    """folder with config.json, weights/inputs/outputs.safetensors"""
    tol: float = DEFAULT_TOL
    """max abs error allowed per layer"""
    device: str = "cpu"
    """torch device to run on"""


def main(argv: list[str] | None = None) -> int:
    from common.typed_cli import parse

    args = parse(
        ParityOptions, sys.argv[1:] if argv is None else argv, prog="python -m model.vggt_omega.parity"
    )
    try:
        errors = run_parity(Path(args.fixture_dir), args.device)
    except (ValueError, TypeError, FileNotFoundError) as e:  # FixtureMismatch is a ValueError
        print(f"parity: cannot compare: {e}", file=sys.stderr)
        return 2
    failed = False
    for index, error in errors.items():
        status = "ok" if error <= args.tol else "FAIL"
        failed |= error > args.tol
        print(f"layer_{index}: max abs error {error:.3e} ({status}, tol {args.tol:.1e})")
    print("parity: " + ("FAILED" if failed else "passed"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
