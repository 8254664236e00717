"""Does encoder pretraining put geometry into the embedded VGGT-Omega? The geometry-trained checkpoint of
`train/pretrain_encoder.py` vs the embedded random-init encoder it starts from, side by side on held-out scenes.

    uv run python benchmarks/bench_encoder.py --checkpoint outputs/encoder_embedded/encoder.safetensors \
        --held-out HELD_OUT_DATASET --decoder-train TRAIN_DATASET... [--resolution 64 --every 10 --stride 2]

HELD_OUT_DATASET holds scenes the encoder never saw (other init states and tasks than its training data), with
the simulator's depth and the stored cameras (`pipeline ingest robosuite --depth`). Per encoder, through the
project's own commands:

1. heads: `pipeline probe --resolution R` on every --every-th frame of every held-out episode, all views jointly:
   depth AbsRel / delta < 1.25 against the simulator (median-scaled), and the camera head against the stored
   cameras (rotation and translation-direction error of the second view relative to the first, FoV error);
2. tokens: `pipeline cache-vggt` of the wrist view (the main job's settings: resolution R, last layer, bf16) of
   the --decoder-train datasets and the held-out one; the frozen per-patch depth decoder of
   benchmarks/bench_geometry_probe.py (model/depth_probe.py) trained on every --stride-th cached frame of the
   --decoder-train datasets, then applied to the held-out frames (the "real p_{t+1}" column there: 0.149 AbsRel
   with the random-init encoder on the main job's demos, 2026-12-18).

Stages resume (probe folders and caches are kept in --out). Writes a dated section of docs/benchmarks.md;
`--no-doc` prints only.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.harness import load_average, machine_lines, md_table, write_dated_section  # noqa: E402
from common.typed_cli import parse  # noqa: E402

ENCODERS = ("random-init", "trained")
CELL = 4  # decoder output: 4 x 4 depths per patch, as bench_geometry_probe


@dataclasses.dataclass
class EncoderBenchOptions:
    """The geometry-trained embedded VGGT-Omega vs its random init: heads and a frozen decoder on held-out
    scenes."""

    checkpoint: str
    """the trained encoder (train/pretrain_encoder.py's encoder.safetensors)"""
    held_out: str
    """dataset of held-out scenes with depth and cameras"""
    decoder_train: tuple[str, ...]
    """datasets the depth decoder trains on (e.g. the encoder's own training data)"""
    out: str = "outputs/bench_encoder"
    """work folder (resumable)"""
    resolution: int = 64
    """model input resolution of probe and caches (the main job's cache resolution)"""
    every: int = 10
    """probe every N-th frame of each held-out episode"""
    stride: int = 2
    """decoder: every N-th frame (training and held-out)"""
    decoder_steps: int = 3000
    """training steps of the depth decoder"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""


def run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def encoder_args(args: EncoderBenchOptions, encoder: str) -> list[str]:
    return ["--checkpoint", args.checkpoint] if encoder == "trained" else ["--encoder", "embedded"]


def probe(args: EncoderBenchOptions, encoder: str) -> dict:
    """`pipeline probe` of every held-out episode; its probe.json (kept: a rerun reads it)."""
    from pipeline.dataset import ShardedDataset

    out = Path(args.out) / f"probe_{encoder}"
    if not (out / "probe.json").exists():
        episodes = ",".join(str(i) for i in range(len(ShardedDataset(args.held_out).episodes)))
        cmd = [sys.executable, "-m", "pipeline.cli", "probe", args.held_out, "--out", str(out), "--overwrite"]
        cmd += ["--resolution", str(args.resolution), "--episodes", episodes, "--every", str(args.every)]
        run([*cmd, "--max-points", "2000", *encoder_args(args, encoder)])
    return json.loads((out / "probe.json").read_text())


def cache(args: EncoderBenchOptions, dataset: str, encoder: str) -> Path:
    """The wrist-view cache of `dataset` with the main job's settings (cache-vggt resumes a complete one)."""
    cmd = [sys.executable, "-m", "pipeline.cli", "cache-vggt", dataset, "--target-view", "wrist"]
    cmd += ["--resolution", str(args.resolution), "--dtype", "bf16", "--frame-stride", str(args.stride)]
    run([*cmd, "--no-progress", *encoder_args(args, encoder)])
    if encoder == "trained":
        from pipeline.shards import sha256_file

        prefix = f"vggt-omega-{sha256_file(Path(args.checkpoint))[:12]}-"
    else:
        prefix = "vggt-omega-embedded-"
    found = [
        p
        for p in sorted((Path(dataset) / "caches").iterdir())
        if p.name.startswith(prefix) and f"-r{args.resolution}-" in p.name and f"-s{args.stride}-" in p.name
    ]
    return found[0]


def tokens_and_depth(cache_dir: Path) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
    """Every cached frame's wrist patch tokens [N, P, D] (last layer) and ground-truth depth [N, gh*4, gw*4]
    (the cache's input frame, block-averaged), with the patch grid."""
    from model.depth_probe import downsample_depth
    from model.vggt_omega.preprocess import preprocess_depth, preprocessed_shape
    from pipeline.cache import open_cache

    tokens_cache = open_cache(str(cache_dir))
    d = tokens_cache.descriptor
    ds = tokens_cache.dataset
    view = ds.spec.view(d["target_view"])
    shape = preprocessed_shape(view.height, view.width, d["resolution"])
    grid = (shape[0] // 16, shape[1] // 16)
    tokens, depths = [], []
    for ep in range(len(ds.episodes)):
        for t in range(0, int(ds.lengths[ep]), d["frame_stride"]):
            tokens.append(tokens_cache.read_layers(ep, t, [d["layer"]])[d["layer"]][0].float())
            full = preprocess_depth(ds.depth(ep, d["target_view"], t), d["resolution"], 16, shape)
            depths.append(torch.from_numpy(downsample_depth(full, (grid[0] * CELL, grid[1] * CELL))))
    return torch.stack(tokens), torch.stack(depths), grid


def decoder_errors(args: EncoderBenchOptions, encoder: str) -> dict:
    """The frozen per-patch decoder: fit on the decoder-train caches, errors on the held-out cache."""
    from model.depth_probe import decode, depth_errors, fit_depth_decoder

    parts = [tokens_and_depth(cache(args, d, encoder)) for d in args.decoder_train]
    train_tokens, train_depth = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    test_tokens, test_depth, grid = tokens_and_depth(cache(args, args.held_out, encoder))
    torch.set_num_threads(1)  # tiny ops: intra-op threads only contend
    decoder = fit_depth_decoder(train_tokens, train_depth, grid, CELL, steps=args.decoder_steps)
    fit = depth_errors(decode(decoder, train_tokens), train_depth.numpy())
    predicted = decode(decoder, test_tokens)
    errors = [depth_errors(predicted[i], test_depth[i].numpy()) for i in range(len(test_tokens))]
    kept = [e for e in errors if e is not None]
    return {
        "train_frames": len(train_tokens),
        "held_out_frames": len(kept),
        "train_fit": fit,
        "abs_rel": float(np.mean([e["abs_rel"] for e in kept])),
        "delta_1.25": float(np.mean([e["delta_1.25"] for e in kept])),
    }


def fusion_reference(args: EncoderBenchOptions, probed: dict) -> dict[str, float]:
    """Per view: the AbsRel of the ground truth itself through the dense head's fusion resolution (H/4 x W/4,
    area-downsampled, bilinear back up) on the probed frames: how much of the error sits in detail finer than
    that map (a reference for the heads' numbers, not a model)."""
    import cv2

    from model.depth_probe import depth_errors
    from model.vggt_omega.preprocess import preprocess_depth, preprocessed_shape
    from pipeline.dataset import ShardedDataset

    ds = ShardedDataset(args.held_out)
    out = {}
    for view in probed["views"]:
        spec = ds.spec.view(view)
        height, width = preprocessed_shape(spec.height, spec.width, args.resolution)
        errors = []
        for episode, entry in probed["episodes"].items():
            for t in entry["frames"]:
                gt = preprocess_depth(
                    ds.depth(int(episode), view, int(t)), args.resolution, 16, (height, width)
                )
                small = cv2.resize(np.nan_to_num(gt), (width // 4, height // 4), interpolation=cv2.INTER_AREA)
                back = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
                err = depth_errors(back, gt)
                if err is not None:
                    errors.append(err["abs_rel"])
        out[view] = float(np.mean(errors))
    return out


def main(argv: list[str] | None = None) -> dict:
    args = parse(
        EncoderBenchOptions, sys.argv[1:] if argv is None else argv, prog="benchmarks/bench_encoder.py"
    )
    load_before = load_average()
    seconds: dict[str, float] = {}
    result: dict[str, dict] = {}
    for encoder in ENCODERS:
        start = time.perf_counter()
        probed = probe(args, encoder)
        seconds[f"probe_{encoder}"] = round(time.perf_counter() - start, 1)
        start = time.perf_counter()
        result[encoder] = {
            "note": probed.get("note"),
            "depth": probed["depth_error"],
            "camera": probed["camera_error"],
            "decoder": decoder_errors(args, encoder),
        }
        seconds[f"decoder_{encoder}"] = round(time.perf_counter() - start, 1)
    reference = fusion_reference(args, probed)
    print(json.dumps({"result": result, "fusion_reference": reference, "seconds": seconds}, indent=1))
    if not args.no_doc:
        write_doc(args, result, reference, seconds, load_before)
    return result


def write_doc(
    args: EncoderBenchOptions, result: dict, reference: dict, seconds: dict, load_before: str
) -> None:
    from pipeline.dataset import ShardedDataset

    held = ShardedDataset(args.held_out)
    views = list(result["trained"]["depth"])
    second = next(v for v in result["trained"]["camera"] if "rotation_deg" in result["trained"]["camera"][v])
    rows = []
    for encoder in ENCODERS:
        r = result[encoder]
        depth = [f"{r['depth'][v]['abs_rel']:.3f} / {r['depth'][v]['delta_1.25']:.3f}" for v in views]
        camera = r["camera"][second]
        fov = np.mean([r["camera"][v]["fov_deg"] for v in r["camera"]])
        rows.append(
            [
                "embedded random-init (seed 0)" if encoder == "random-init" else "geometry-trained",
                *depth,
                f"{camera['rotation_deg']:.1f}",
                f"{camera['translation_deg']:.1f}",
                f"{fov:.2f}",
                f"{r['decoder']['abs_rel']:.3f} / {r['decoder']['delta_1.25']:.3f}",
            ]
        )
    rows.append(
        [
            "reference: ground truth at the dense head's fusion map (H/4 x W/4, bilinear up)",
            *[f"{reference[v]:.3f} / -" for v in views],
            "-",
            "-",
            "-",
            "-",
        ]
    )
    trained, random_init = result["trained"], result["random-init"]
    heads = max(trained["depth"][v]["abs_rel"] for v in views)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    decoder_data = ", ".join(f"`{Path(d).name}`" for d in args.decoder_train)
    body = "\n".join(
        [
            f"Script: `uv run python benchmarks/bench_encoder.py --checkpoint {args.checkpoint} --held-out "
            f"{args.held_out} --decoder-train {' '.join(args.decoder_train)} --resolution {args.resolution} --every "
            f"{args.every} --stride {args.stride} --decoder-steps {args.decoder_steps}` ({stamp})",
            "",
            *machine_lines(),
            f"- load average before / after: {load_before} / {load_average()}",
            f"- trained encoder: `{Path(args.checkpoint).name}`: {trained['note']}",
            f"- held-out scenes: `{Path(args.held_out).name}`, {len(held.episodes)} episodes "
            f"({', '.join(sorted({e['task'] for e in held.episodes}))}), views {views}, every {args.every}-th frame "
            f"probed ({trained['camera'][second]['frames']} frames) at {args.resolution} px",
            f"- depth decoder: trained on every {args.stride}-th cached wrist frame of {decoder_data} "
            f"({trained['decoder']['train_frames']} frames, {args.decoder_steps} steps), frozen, applied to "
            f"{trained['decoder']['held_out_frames']} held-out frames; fit on its training frames: random-init "
            f"{random_init['decoder']['train_fit']['abs_rel']:.3f}, trained {trained['decoder']['train_fit']['abs_rel']:.3f} "
            "AbsRel",
            f"- stage seconds: {seconds}",
            "",
            md_table(
                [
                    "encoder",
                    *[f"heads depth {v}: AbsRel / δ<1.25" for v in views],
                    f"rotation {second} (deg)",
                    "translation direction (deg)",
                    "FoV (deg)",
                    "decoder on wrist tokens: AbsRel / δ<1.25",
                ],
                rows,
            ),
            "",
            f"**Result** (targets: heads AbsRel <= 0.05; decoder well below 0.149): heads AbsRel {heads:.3f} at worst "
            f"over the views (target {'met' if heads <= 0.05 else 'NOT met'}); decoder "
            f"{trained['decoder']['abs_rel']:.3f} trained vs {random_init['decoder']['abs_rel']:.3f} random-init on "
            "the same frames (depth errors after median scaling; camera errors of the camera head, relative to the "
            "first view).",
        ]
    )
    write_dated_section(
        "encoder", "Encoder pretraining: geometry-trained vs random-init embedded VGGT-Omega", body, stamp
    )


if __name__ == "__main__":
    main()
