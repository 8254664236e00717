"""How much geometry does the world model predict? A frozen depth decoder on the world model's token space,
applied to the real next-step tokens, the world model's predicted ones and the copy-last-frame baseline.

    uv run python benchmarks/bench_geometry_probe.py --collected DEMOS --policy POLICY_DIR \
        [--episodes 8 --held-out 2 --every 2 --out outputs/bench_geometry_probe]

DEMOS is a `sim_eval/collect.py` output (LIBERO-layout HDF5 with MuJoCo states, the main job's `collected/`);
POLICY_DIR an exported GWM-VLA policy trained on such demos with the world model on (the main job's
`policy/`). Stages, each through the project's own commands: the first --episodes demo files re-rendered
with the simulator's depth (`pipeline ingest robosuite --depth`, the policy's cameras and resolution) ->
the VGGT-Omega cache of the wrist view with the main job's settings (embedded encoder, or --checkpoint) ->
a depth decoder (model.depth_probe) trained on the tokens of every frame of the first episodes -> ground-truth
wrist depth, frozen -> on the last --held-out episodes, every --every-th window: decoder(p_{t+1}) (real),
decoder(p_hat_{t+1}) (the world model, teacher-forced as in L_wm), decoder(p_t) (copy last frame), each
against the ground-truth depth of t+1 (AbsRel, delta < 1.25 after median scaling). Writes a dated section of
docs/benchmarks.md (earlier runs stay); `--no-doc` prints only.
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
from common.contract import LIBERO_AGENTVIEW, LIBERO_WRIST, THIRD_PERSON, WRIST  # noqa: E402
from common.typed_cli import parse  # noqa: E402
from pipeline.fsutil import atomic_write_bytes, sha256_file  # noqa: E402

# the main job's views (camera:role:view)
CAMERAS = f"{LIBERO_AGENTVIEW}:{THIRD_PERSON}:agentview,{LIBERO_WRIST}:{WRIST}:eye_in_hand"
CACHE_RESOLUTION = 64  # the main job's --cache-resolution


@dataclasses.dataclass
class GeometryProbeOptions:
    """Depth decoded from the world model's predicted tokens vs the real next-step tokens vs copy-last."""

    collected: str
    """a sim_eval/collect.py output (LIBERO-layout HDF5 demos with MuJoCo states)"""
    policy: str
    """an exported GWM-VLA policy folder (python -m train.export), trained with the world model on"""
    out: str = "outputs/bench_geometry_probe"
    """work folder (resumable: stages whose outputs exist are skipped)"""
    episodes: int = 8
    """demo files re-rendered with depth"""
    held_out: int = 2
    """the last N of them: the decoder never sees them; the three errors are measured on them"""
    every: int = 2
    """evaluate every N-th window of a held-out episode"""
    decoder_steps: int = 3000
    """training steps of the depth decoder"""
    checkpoint: str | None = None
    """VGGT-Omega weights for the cache (default: the embedded random-init encoder, as the main job)"""
    config: str | None = None
    """with --checkpoint: passed to `pipeline cache-vggt --config` (a reduced model's config.json)"""
    result_json: str | None = None
    """also write the result (the printed JSON) to this file (benchmarks/bench_robustness.py reads it)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""


def run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def prepare(args: GeometryProbeOptions, resolution: int) -> tuple[Path, Path, dict[str, float]]:
    """(dataset with depth, cache dir, stage seconds)."""
    out = Path(args.out)
    files = sorted(Path(args.collected).rglob("*.hdf5"))[: args.episodes]
    if len(files) < args.episodes or args.held_out >= args.episodes:
        raise SystemExit(
            f"{args.collected}: {len(files)} demo files; need --episodes {args.episodes} > --held-out"
        )
    src = out / "demos"
    src.mkdir(parents=True, exist_ok=True)
    for f in files:  # the chosen files, by link (the collection is left as it is)
        link = src / f.name
        if not link.exists():
            link.symlink_to(f.resolve())
    dataset, seconds = out / "dataset", {}
    py = [sys.executable, "-m", "pipeline.cli"]
    start = time.perf_counter()
    if not (dataset / "dataset.json").exists():
        ingest = [
            *py,
            "ingest",
            "robosuite",
            str(src),
            "--out",
            str(dataset),
            "--cameras",
            CAMERAS,
            "--depth",
        ]
        run([*ingest, "--resolution", str(resolution), "--workers", "2", "--no-progress"])
    seconds["ingest"] = round(time.perf_counter() - start, 1)
    start = time.perf_counter()
    cache_cmd = [
        *py,
        "cache-vggt",
        str(dataset),
        "--target-view",
        "wrist",
        "--resolution",
        str(CACHE_RESOLUTION),
    ]
    cache_cmd += ["--dtype", "bf16", "--no-progress"]
    cache_cmd += ["--checkpoint", args.checkpoint] if args.checkpoint else ["--encoder", "embedded"]
    cache_cmd += ["--config", args.config] if args.checkpoint and args.config else []
    run(cache_cmd)  # resumes: a complete cache is kept
    seconds["cache"] = round(time.perf_counter() - start, 1)
    # the cache of this run's encoder (caches of other encoders may lie beside it: --out shared by encoders)
    sha = sha256_file(args.checkpoint) if args.checkpoint else None
    caches = sorted(
        p
        for p in (dataset / "caches").iterdir()
        if (p / "cache.json").exists()
        and (
            json.loads((p / "cache.json").read_text()).get("checkpoint_sha256") == sha
            if sha
            else p.name.startswith("vggt-omega-embedded-")
        )
        and f"-r{CACHE_RESOLUTION}-" in p.name
    )
    return dataset, caches[0], seconds


def main(argv: list[str] | None = None) -> dict:
    from model.depth_probe import (
        decode,
        depth_errors,
        downsample_depth,
        fit_depth_decoder,
        world_model_predictions,
    )
    from model.gwm_vla import load_policy
    from model.vggt_omega.preprocess import preprocess_depth, preprocessed_shape
    from pipeline.dataset import ShardedDataset
    from pipeline.loader import WindowDataset, collate_windows

    args = parse(
        GeometryProbeOptions,
        sys.argv[1:] if argv is None else argv,
        prog="benchmarks/bench_geometry_probe.py",
    )
    load_before = load_average()
    model = load_policy(args.policy)
    cfg = model.cfg
    policy_views = json.loads((Path(args.policy) / "config.json").read_text())["dataset"]["views"]
    resolution = int(policy_views[0]["height"])
    dataset_dir, cache_dir, seconds = prepare(args, resolution)
    ds = ShardedDataset(str(dataset_dir))
    cache = json.loads((cache_dir / "cache.json").read_text())
    windows = WindowDataset(
        ds, horizon=cfg.horizon, cache=str(cache_dir), views=[v["name"] for v in policy_views]
    )
    target = cache["target_view"]
    spec = ds.spec.view(target)
    input_shape = preprocessed_shape(
        spec.height, spec.width, cache["resolution"]
    )  # the encoder's input frame
    grid = (input_shape[0] // 16 // cache["pool"], input_shape[1] // 16 // cache["pool"])
    if grid[0] * grid[1] != cache["num_patch_tokens"]:
        raise SystemExit(f"{cache_dir}: {cache['num_patch_tokens']} patch tokens, expected a {grid} grid")
    cell = 4
    depth_shape = (grid[0] * cell, grid[1] * cell)

    def gt(ep: int, t: int) -> np.ndarray:  # ground truth in the cache's input frame, block-averaged
        full = preprocess_depth(ds.depth(ep, target, t), cache["resolution"], 16, input_shape)
        return downsample_depth(full, depth_shape)

    n = len(ds.episodes)
    train_eps, test_eps = list(range(n - args.held_out)), list(range(n - args.held_out, n))
    start = time.perf_counter()
    tokens, depths = [], []
    for ep in train_eps:
        for t in range(int(ds.lengths[ep])):
            item = windows[int(windows.starts[ep]) + t]
            tokens.append(item["wm.patch_tokens"][0].float())
            depths.append(torch.from_numpy(gt(ep, t)))
    torch.set_num_threads(1)  # tiny ops: intra-op threads only contend
    decoder = fit_depth_decoder(
        torch.stack(tokens), torch.stack(depths), grid, cell, steps=args.decoder_steps
    )
    torch.set_num_threads(2)
    seconds["decoder"] = round(time.perf_counter() - start, 1)
    train_fit = depth_errors(decode(decoder, torch.stack(tokens)), torch.stack(depths).numpy())

    start = time.perf_counter()
    per_episode, rows = {}, []
    for ep in test_eps:
        errs: dict[str, list[dict[str, float]]] = {"real": [], "pred": [], "copy": []}
        starts = list(range(0, int(ds.lengths[ep]) - 1, args.every))
        for i in range(0, len(starts), 8):
            idx = [int(windows.starts[ep]) + t for t in starts[i : i + 8]]
            batch = collate_windows([windows[j] for j in idx])
            got = world_model_predictions(model, batch)
            for k, t in enumerate(starts[i : i + 8]):
                truth = gt(ep, t + 1)
                for name in errs:
                    err = depth_errors(decode(decoder, got[name][k : k + 1, 0])[0], truth)
                    if err is not None:
                        errs[name].append(err)
        summary = {
            name: {m: float(np.mean([e[m] for e in v])) for m in ("abs_rel", "delta_1.25")}
            for name, v in errs.items()
        }
        per_episode[ds.episodes[ep]["key"]] = {**summary, "windows": len(starts)}
        rows.append(
            [
                f"{ep} (`{Path(ds.episodes[ep]['key']).name}`)",
                str(len(starts)),
                *[
                    f"{summary[n]['abs_rel']:.3f} / {summary[n]['delta_1.25']:.3f}"
                    for n in ("real", "pred", "copy")
                ],
            ]
        )
    seconds["evaluate"] = round(time.perf_counter() - start, 1)
    overall = {
        name: {
            m: float(np.mean([per_episode[k][name][m] for k in per_episode]))
            for m in ("abs_rel", "delta_1.25")
        }
        for name in ("real", "pred", "copy")
    }
    rows.append(
        [
            "**all held-out**",
            str(sum(v["windows"] for v in per_episode.values())),
            *[
                f"**{overall[n]['abs_rel']:.3f} / {overall[n]['delta_1.25']:.3f}**"
                for n in ("real", "pred", "copy")
            ],
        ]
    )
    result = {
        "per_episode": per_episode,
        "overall": overall,
        "train_fit": train_fit,
        "seconds": seconds,
        "encoder": cache.get("encoder_note") or cache.get("encoder"),
    }
    print(json.dumps(result, indent=1))
    if args.result_json:
        atomic_write_bytes(Path(args.result_json), (json.dumps(result, indent=1) + "\n").encode())
    if not args.no_doc:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        encoder = (
            "the embedded random-init VGGT-Omega (reduced size, NOT pretrained: its tokens are random image features)"
            if not args.checkpoint
            else f"VGGT-Omega from `{Path(args.checkpoint).name}`"
        )
        body = "\n".join(
            [
                f"Script: `uv run python benchmarks/bench_geometry_probe.py --episodes {args.episodes} --held-out "
                f"{args.held_out} --every {args.every} --decoder-steps {args.decoder_steps}` with the main job's demos "
                f"and policy ({stamp})",
                "",
                *machine_lines(),
                f"- load average before / after: {load_before} / {load_average()}",
                f"- encoder of the cache (the world model's token space): {encoder}; target view `{target}`, layer "
                f"{cache['layer']}, {cache['num_patch_tokens']} patch tokens ({grid[0]}x{grid[1]}) at "
                f"{cache['resolution']} px",
                f"- data: {args.episodes} of the main job's collected demos re-rendered by `pipeline ingest robosuite "
                f"--depth` at {resolution} px (images and the simulator's depth); the decoder trains on every frame "
                f"of the first {len(train_eps)} episodes ({len(tokens)} frames, {args.decoder_steps} steps; its fit "
                f"there: AbsRel {train_fit['abs_rel']:.3f}, delta<1.25 {train_fit['delta_1.25']:.3f}) and is frozen; "
                f"the last {args.held_out} episodes are held out from the decoder (the policy was trained on all the "
                "main job's demos: these are training episodes of the world model)",
                f"- depth target: ground-truth wrist depth in the cache's input frame, block-averaged to "
                f"{depth_shape[0]}x{depth_shape[1]} ({cell}x{cell} per patch); errors after median scaling",
                f"- stage seconds: {seconds}",
                "",
                md_table(
                    [
                        "held-out episode",
                        "windows",
                        "real p_{t+1}: AbsRel / δ<1.25",
                        "world model p̂_{t+1}",
                        "copy last p_t",
                    ],
                    rows,
                ),
                "",
                f"**Result**: world model {overall['pred']['abs_rel']:.3f} AbsRel vs real next tokens "
                f"{overall['real']['abs_rel']:.3f} (gap {overall['pred']['abs_rel'] - overall['real']['abs_rel']:+.3f}) "
                f"and copy-last {overall['copy']['abs_rel']:.3f} "
                f"(world model − copy-last {overall['pred']['abs_rel'] - overall['copy']['abs_rel']:+.3f}; lower is "
                "better): "
                + (
                    "the predicted tokens carry LESS decodable depth than repeating the last frame"
                    if overall["pred"]["abs_rel"] > overall["copy"]["abs_rel"]
                    else "the predicted tokens carry more decodable depth than repeating the last frame"
                )
                + " (one policy, one decoder seed, the held-out episodes above; with the embedded random-init "
                "encoder this measures the probe on random features, not VGGT-Omega's geometry).",
            ]
        )
        write_dated_section(
            "geometry_probe", "Geometry probe: depth read from the world model's predictions", body, stamp
        )
    return result


if __name__ == "__main__":
    main()
