"""Parity check against an official-output fixture folder.

    python -m model.vggt_omega.parity FIXTURE_DIR [--tol 1e-4] [--device cpu]

The folder holds `config.json` (hyper-parameters, see `AggregatorConfig.from_fixture_config`),
`weights.safetensors` (keys `aggregator.*`), `inputs.safetensors` (`images` [B, S, 3, H, W] in [0, 1]) and
`outputs.safetensors` (`layer_<i>` [B, S, 17+P, 2D] for every returned layer, optional `patch_start_idx`).
The model is rebuilt from the config, loaded strictly and run in float32 with autocast off; the max abs
error of every returned layer is printed. Exit status: 0 all within tol, 1 above tol, 2 the fixture and the
model do not fit together (keys, shapes, layers).

A heads fixture (outputs `pose_enc`, `depth`, `depth_conf`, optional `camera_and_register_tokens` and
`derived.*`; weights `aggregator.*`, `camera_head.*`, `dense_head.*`; config as in
`VGGTOmegaConfig.from_fixture_config`) runs `VGGTOmegaWithHeads` instead and checks every output against the
fixture README's tolerances (`HEADS_TOLERANCES`: absolute, relative or per-point relative); `--tol` then
bounds the `aggregator.layer_<i>` tensors of `intermediates.safetensors`, when present.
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
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from torch import Tensor

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.checkpoint import load_aggregator, load_vggt_omega
from model.vggt_omega.config import AggregatorConfig
from model.vggt_omega.geometry import depth_to_world_points, pose_encoding_to_camera
from model.vggt_omega.heads import VGGTOmegaConfig, VGGTOmegaWithHeads

DEFAULT_TOL = 1e-4
_LAYER_KEY = re.compile(r"layer_(\d+)")
_FIXTURE_FILES = ("config.json", "weights.safetensors", "inputs.safetensors", "outputs.safetensors")


class FixtureMismatch(ValueError):
    """The fixture cannot be compared with the model (missing file, layer or shape)."""


def load_fixture(
    fixture_dir: str | Path, device: str = "cpu"
) -> tuple[Aggregator, Tensor, dict[str, Tensor]]:
    """-> (strictly loaded model, images [B, S, 3, H, W], outputs dict) for a fixture folder."""
    root, config, images, outputs = _read_fixture(fixture_dir)
    model = load_aggregator(
        root / "weights.safetensors", AggregatorConfig.from_fixture_config(config), device=device
    )
    return model, images.to(device), outputs


def _read_fixture(fixture_dir: str | Path) -> tuple[Path, dict, Tensor, dict[str, Tensor]]:
    """(folder, config.json content, inputs' images, outputs) of a fixture folder; FixtureMismatch naming a
    missing file or tensor."""
    root = Path(fixture_dir)
    for name in _FIXTURE_FILES:
        if not (root / name).is_file():
            raise FixtureMismatch(f"{root}: missing {name}")
    inputs = load_file(str(root / "inputs.safetensors"))
    if "images" not in inputs:
        raise FixtureMismatch(f"{root / 'inputs.safetensors'}: no 'images' tensor (keys: {sorted(inputs)})")
    return (
        root,
        json.loads((root / "config.json").read_text()),
        inputs["images"],
        load_file(str(root / "outputs.safetensors")),
    )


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


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """`metric`: 'abs' (max |d|), 'rel' (max |d| / |ref|) or 'point' (max per-point ||d|| / ||ref||)."""

    metric: str
    tol: float


# The heads fixture README's suggested float32 tolerances.
HEADS_TOLERANCES: dict[str, Tolerance] = {
    "pose_enc": Tolerance("abs", 5e-6),
    "depth": Tolerance("rel", 3e-5),
    "depth_conf": Tolerance("rel", 3e-5),
    "camera_and_register_tokens": Tolerance("abs", 2e-5),
    "derived.extrinsics": Tolerance("abs", 1e-5),
    "derived.intrinsics": Tolerance("rel", 5e-5),
    "derived.world_points_from_depth": Tolerance("point", 5e-5),
}
_REQUIRED_HEAD_OUTPUTS = ("pose_enc", "depth", "depth_conf")
_METRIC_NAMES = {"abs": "abs", "rel": "rel", "point": "per-point rel"}


@dataclasses.dataclass(frozen=True)
class OutputError:
    """Error of one output: `max_abs` always, `error` in the tolerance's metric."""

    name: str
    max_abs: float
    error: float
    tolerance: Tolerance

    @property
    def passed(self) -> bool:
        return self.error <= self.tolerance.tol


def is_heads_fixture(fixture_dir: str | Path) -> bool:
    """True when the folder's outputs.safetensors holds head outputs (`pose_enc` or `depth`)."""
    path = Path(fixture_dir) / "outputs.safetensors"
    if not path.is_file():
        return False
    with safe_open(str(path), framework="pt") as f:
        keys = set(f.keys())
    return bool(keys & {"pose_enc", "depth"})


def load_heads_fixture(
    fixture_dir: str | Path, device: str = "cpu"
) -> tuple[VGGTOmegaWithHeads, Tensor, dict[str, Tensor], dict[str, Tensor]]:
    """-> (strictly loaded full model, images [B, S, 3, H, W], outputs, intermediates ({} if absent))."""
    root, config, images, outputs = _read_fixture(fixture_dir)
    model = load_vggt_omega(
        root / "weights.safetensors", VGGTOmegaConfig.from_fixture_config(config), device=device
    )
    missing = [k for k in _REQUIRED_HEAD_OUTPUTS if k not in outputs]
    if missing:
        raise FixtureMismatch(f"{root / 'outputs.safetensors'}: no {missing} (keys: {sorted(outputs)})")
    inter_path = root / "intermediates.safetensors"
    intermediates = load_file(str(inter_path)) if inter_path.is_file() else {}
    return model, images.to(device), outputs, intermediates


def run_heads_parity(
    fixture_dir: str | Path, device: str = "cpu", layer_tol: float = DEFAULT_TOL
) -> list[OutputError]:
    """Errors of every recorded head output, derived camera / point output and stored aggregator layer
    (float32, autocast off); raises FixtureMismatch on structure."""
    model, images, outputs, intermediates = load_heads_fixture(fixture_dir, device)
    _, _, _, height, width = images.shape
    with torch.autocast(device_type=images.device.type, enabled=False), torch.no_grad():
        produced = model(images.float())
        extrinsics, intrinsics = pose_encoding_to_camera(produced["pose_enc"], (height, width))
        produced["derived.extrinsics"], produced["derived.intrinsics"] = extrinsics, intrinsics
        produced["derived.world_points_from_depth"] = depth_to_world_points(
            produced["depth"], extrinsics, intrinsics
        )
        layer_refs = {
            int(m.group(1)): t
            for k, t in intermediates.items()
            if (m := re.fullmatch(r"aggregator\.layer_(\d+)", k))
        }
        layers = model.aggregator(images.float(), layers=sorted(layer_refs)) if layer_refs else []
    results = []
    for name, tolerance in HEADS_TOLERANCES.items():
        if name in outputs:
            results.append(_compare(name, produced[name], outputs[name].to(images.device), tolerance))
    for index, ref in sorted(layer_refs.items()):
        ours = layers[index] if index < len(layers) else None
        if ours is None:
            raise FixtureMismatch(f"aggregator.layer_{index}: the aggregator has {len(layers)} layers")
        results.append(
            _compare(f"aggregator.layer_{index}", ours, ref.to(images.device), Tolerance("abs", layer_tol))
        )
    return results


def _compare(name: str, ours: Tensor, ref: Tensor, tolerance: Tolerance) -> OutputError:
    if ours.shape != ref.shape:
        raise FixtureMismatch(f"{name}: model shape {tuple(ours.shape)} vs fixture {tuple(ref.shape)}")
    ours, ref = ours.double(), ref.double()
    diff = (ours - ref).abs()
    if tolerance.metric == "abs":
        error = diff
    elif tolerance.metric == "rel":
        error = torch.where(diff == 0, 0.0, diff / ref.abs())  # a zero reference allows only zero error
    elif tolerance.metric == "point":
        point_diff = (ours - ref).norm(dim=-1)
        error = torch.where(point_diff == 0, 0.0, point_diff / ref.norm(dim=-1))
    else:
        raise ValueError(f"{name}: unknown tolerance metric {tolerance.metric!r}")
    return OutputError(name, diff.max().item(), error.max().item(), tolerance)


def _report_heads(results: list[OutputError]) -> bool:
    """Print one line per output; True when any is above its tolerance."""
    for r in results:
        metric = r.tolerance.metric
        extra = "" if metric == "abs" else f", max {_METRIC_NAMES[metric]} error {r.error:.3e}"
        status = "ok" if r.passed else "FAIL"
        print(
            f"{r.name}: max abs error {r.max_abs:.3e}{extra} ({status}, {metric} tol {r.tolerance.tol:.1e})"
        )
    return not all(r.passed for r in results)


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
    root = Path(args.fixture_dir)
    try:
        heads = is_heads_fixture(root)
        heads_results = run_heads_parity(root, args.device, layer_tol=args.tol) if heads else []
        errors = {} if heads else run_parity(root, args.device)
    except (ValueError, TypeError, OSError, SafetensorError) as e:  # FixtureMismatch is a ValueError
        print(f"parity: cannot compare: {e}", file=sys.stderr)
        return 2
    failed = _report_heads(heads_results) if heads else False
    for index, error in errors.items():
        status = "ok" if error <= args.tol else "FAIL"
        failed |= error > args.tol
        print(f"layer_{index}: max abs error {error:.3e} ({status}, tol {args.tol:.1e})")
    print("parity: " + ("FAILED" if failed else "passed"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
