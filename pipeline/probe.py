"""Geometry probe: VGGT-Omega's camera and depth heads on dataset frames -> depth / confidence PNGs, a coloured
point cloud (PLY) and a COLMAP reconstruction per frame, and a contact sheet per episode.

    pipeline probe DATASET --out DIR [--checkpoint VGGT.safetensors | --encoder embedded]
        [--episodes 0,3] [--frames 0,20,40 | --every 20] [--resolution 224] [--views agentview,eye_in_hand]

All views of a timestep run through the model jointly (as `pipeline cache-vggt` does), so the first view's
camera is the world frame of that timestep's points and cameras. Per episode (OUT/episode_<index>/):

- `frame_<t>/<view>_depth.png` (16-bit, depth = value / 65535 * depth_max, `depth_max` in probe.json),
  `<view>_depth_vis.png` (turbo colour map), `<view>_conf.png` (8-bit, confidence / its max), `<view>_image.png`
  (the model's input);
- `frame_<t>/points.ply` (binary PLY, coloured; written by pycolmap) and `frame_<t>/colmap/` (a COLMAP
  reconstruction written by pycolmap: one PINHOLE camera and one posed image per view, the same points);
- `contact_sheet.png`: one row per frame, for each view the image, depth and confidence side by side.

Views whose dataset holds ground-truth depth (`pipeline ingest robosuite --depth`) get the heads' depth error
per frame and in all (AbsRel and delta < 1.25 after median scale alignment; `depth_error` in probe.json).
Datasets with cameras (docs/format.md "Cameras") get the camera head's errors against them (`camera_error`): for
each view after the first, the rotation and translation-direction error of its pose relative to the first
view, and for every view the field-of-view error, in degrees.

`--encoder embedded` uses the embedded random-init VGGT-Omega with random-init heads: its depth and cameras are
NOT geometry (they show that the probe runs). Points kept per frame: confidence >= its `--conf-quantile`
quantile, then at most `--max-points` (a deterministic stride). The output folder is written to a temporary
sibling and renamed into place, so a failed probe leaves nothing.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Any, Literal

import cv2
import numpy as np
import torch
import tyro

from common.exitcodes import BadInput
from model.depth_probe import depth_errors
from model.vggt_omega.preprocess import preprocess_depth

ENCODERS = ("vggt-omega", "embedded")
DEPTH_PNG_MAX = 65535


@dataclasses.dataclass
class ProbeOptions:
    """Depth, confidence, cameras and points of VGGT-Omega's heads on dataset frames (PNG, PLY, COLMAP)."""

    dataset: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DATASET")]
    """dataset directory written by `pipeline ingest`"""
    out: str = "outputs/probe"
    """output folder (refused if it exists, unless --overwrite)"""
    encoder: Literal["vggt-omega", "embedded"] = "vggt-omega"
    """vggt-omega: the official checkpoint of --checkpoint (camera_head.* and dense_head.* needed); embedded:
    the embedded random-init model with random-init heads (NOT geometry)"""
    checkpoint: str | None = None
    """official VGGT-Omega weights (.safetensors or .pt)"""
    cache: str | None = None
    """run the dense head on this multi-layer cache (`cache-vggt --layers` with the dense head's layers, pool 1)
    instead of the images: depth and confidence of the cache's target view only (no cameras: the camera head
    attends across all views, which a target-view cache does not hold), so no PLY / COLMAP"""
    model_config: str | None = None
    """a fixture-style config.json for a checkpoint of another size (default: the config the checkpoint records,
    as encoder pretraining's export does, else the 1B-512 model)"""
    episodes: str = "0"
    """episode indices, comma list"""
    frames: str = ""
    """frame indices, comma list ('' = every --every frames)"""
    every: int = 20
    """frame stride when --frames is empty"""
    views: str = ""
    """views, comma list, the first is the world frame ('' = the dataset's views in order)"""
    resolution: int = 224
    """model input resolution (token budget (resolution / 16)^2 per view)"""
    conf_quantile: float = 0.5
    """points kept: confidence at or above this quantile of the frame's"""
    max_points: int = 50_000
    """at most this many points per frame (PLY and COLMAP)"""
    device: str = "cpu"
    """torch device"""
    overwrite: bool = False
    """replace an existing output folder"""

    def __post_init__(self) -> None:
        if self.encoder == "vggt-omega" and not self.checkpoint:
            raise ValueError("--encoder vggt-omega needs --checkpoint (or use --encoder embedded)")
        if self.encoder == "embedded" and (self.checkpoint or self.model_config):
            raise ValueError("--encoder embedded takes no --checkpoint / --model-config")
        if self.resolution <= 0 or self.resolution % 16:
            raise ValueError(f"--resolution must be a positive multiple of 16, got {self.resolution}")
        if not 0.0 <= self.conf_quantile < 1.0:
            raise ValueError(f"--conf-quantile must be in [0, 1), got {self.conf_quantile}")
        if self.max_points < 1 or self.every < 1:
            raise ValueError("--max-points and --every must be >= 1")


def _int_list(text: str, what: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise BadInput(f"--{what}: expected a comma list of integers, got {text!r}") from None


def load_model(args: ProbeOptions, device: torch.device):
    """(model with heads, description for probe.json)."""
    from model.vggt_omega.checkpoint import load_vggt_omega

    if args.encoder == "embedded":
        from model.vggt_omega.embedded import EMBEDDED_NOTE, EMBEDDED_SEED, build_embedded_with_heads

        note = (
            EMBEDDED_NOTE.format(seed=EMBEDDED_SEED)
            + "; heads random-init too: depth and cameras are NOT geometry"
        )
        print(f"probe: {note}", file=sys.stderr)
        return build_embedded_with_heads(EMBEDDED_SEED, device), {"encoder": "embedded", "note": note}
    from model.vggt_omega.heads import VGGTOmegaConfig

    config = None
    if args.model_config:
        try:
            config = VGGTOmegaConfig.from_fixture_config(json.loads(Path(args.model_config).read_text()))
        except (OSError, ValueError, KeyError) as e:
            raise BadInput(f"{args.model_config}: not a usable model config ({e})") from None
    assert args.checkpoint is not None
    if not Path(args.checkpoint).is_file():
        raise BadInput(f"--checkpoint {args.checkpoint}: no such file")
    try:
        model = load_vggt_omega(args.checkpoint, config, device)
    except (ValueError, KeyError, RuntimeError) as e:  # missing head keys, wrong shapes: named by the loader
        raise BadInput(f"{args.checkpoint}: {e}") from None
    from model.vggt_omega.export import recorded_note

    described = {"encoder": "vggt-omega", "checkpoint": Path(args.checkpoint).name}
    note = recorded_note(
        args.checkpoint
    )  # what the weights are, when the checkpoint says (encoder pretraining)
    return model, {**described, "note": note} if note else described


def select_frames(args: ProbeOptions, lengths: np.ndarray) -> dict[int, list[int]]:
    """episode -> frames; out-of-range episodes or frames stop with their values and the valid range."""
    episodes = _int_list(args.episodes, "episodes")
    if not episodes:
        raise BadInput("--episodes: no episode given")
    chosen = _int_list(args.frames, "frames")
    plan = {}
    for e in episodes:
        if not 0 <= e < len(lengths):
            raise BadInput(f"--episodes: episode {e} is out of range [0, {len(lengths)})")
        length = int(lengths[e])
        frames = chosen or list(range(0, length, args.every))
        bad = [t for t in frames if not 0 <= t < length]
        if bad:
            raise BadInput(f"--frames: episode {e} has {length} frames [0, {length}); out of range: {bad}")
        plan[e] = frames
    return plan


def open_head_cache(args: ProbeOptions, ds, model):
    """The cache of --cache checked against the heads: same encoder weights, pool 1, the dense head's layers
    present (missing ones named)."""
    from pipeline.cache import open_cache
    from pipeline.schema import FormatError
    from pipeline.shards import sha256_file

    assert args.cache is not None
    path = args.cache if "/" in args.cache else str(Path(args.dataset) / "caches" / args.cache)
    try:
        cache = open_cache(path, ds)
    except (FormatError, OSError) as e:
        raise BadInput(f"--cache {args.cache}: {e}") from None
    d = cache.descriptor
    if args.encoder == "embedded":
        from model.vggt_omega.embedded import weights_sha256

        sha = weights_sha256(model.aggregator)
    else:
        assert args.checkpoint is not None
        sha = sha256_file(Path(args.checkpoint))
    if d["checkpoint_sha256"] != sha:
        raise BadInput(
            f"{path}: built with encoder weights {d['checkpoint_sha256'][:12]}, the probe's are {sha[:12]}"
        )
    if d["pool"] != 1:
        raise BadInput(
            f"{path}: pooled patch tokens (pool {d['pool']}); the dense head needs the full grid (pool 1)"
        )
    needed = list(model.config.dense_head.intermediate_layer_idx)
    missing = [i for i in needed if i not in cache.layers]
    if missing:
        raise BadInput(
            f"{path}: holds layers {cache.layers}; the dense head reads layers {needed}: {missing} missing "
            f"(cache-vggt --layers {' '.join(map(str, needed))})"
        )
    return cache


@torch.no_grad()
def run_cached_frame(model, cache, ds, episode: int, t: int, device: torch.device) -> dict[str, np.ndarray]:
    """The dense head on the cached target-view tokens of one frame -> image [1, H, W, 3], depth, conf
    [1, H, W] (as run_frame, without cameras or points)."""
    from model.vggt_omega.preprocess import preprocess_views
    from pipeline.schema import FormatError

    d = cache.descriptor
    try:
        stored = cache.read_layers(episode, t)
        image = preprocess_views(
            [ds.frame(episode, d["target_view"], t)], d["resolution"], 16
        )  # [1, 3, H, W]
    except FormatError as bad:
        raise BadInput(str(bad)) from None
    layers: list[torch.Tensor | None] = [None] * model.config.aggregator.depth
    for i, (patch, reg) in stored.items():
        layers[i] = torch.cat([reg, patch])[None, None].float().to(device)  # [1, 1, 17 + P, 2D]
    depth, conf = model.dense_head(layers, tuple(image.shape[-2:]), reg.shape[0])
    return {
        "image": image.permute(0, 2, 3, 1).numpy(),
        "depth": depth[0, ..., 0].float().cpu().numpy(),
        "conf": conf[0].float().cpu().numpy(),
    }


@torch.no_grad()
def run_frame(
    model, images: list[np.ndarray], resolution: int, device: torch.device
) -> dict[str, np.ndarray]:
    """S uint8 views of one timestep -> numpy float arrays: image [S, H, W, 3] in [0, 1], depth [S, H, W],
    conf [S, H, W], extrinsics [S, 3, 4] (camera from world), intrinsics [S, 3, 3], points [S, H, W, 3],
    pose_enc [S, 9]."""
    from model.vggt_omega.geometry import depth_to_world_points, pose_encoding_to_camera
    from model.vggt_omega.preprocess import preprocess_views

    patch = model.config.aggregator.patch_size
    batch = preprocess_views(images, resolution, patch)[None].to(device)  # [1, S, 3, H, W]
    out = model(batch)
    height, width = batch.shape[-2:]
    extrinsics, intrinsics = pose_encoding_to_camera(out["pose_enc"][0].float(), (height, width))  # [S, 3, 4]
    points = depth_to_world_points(out["depth"][0].float(), extrinsics, intrinsics)  # [S, H, W, 3]
    return {
        "image": batch[0].permute(0, 2, 3, 1).float().cpu().numpy(),
        "depth": out["depth"][0, ..., 0].float().cpu().numpy(),
        "conf": out["depth_conf"][0].float().cpu().numpy(),
        "extrinsics": extrinsics.cpu().numpy(),
        "intrinsics": intrinsics.cpu().numpy(),
        "points": points.cpu().numpy(),
        "pose_enc": out["pose_enc"][0].float().cpu().numpy(),
    }


def true_pose_encoding(
    ds, episode: int, views: list[str], t: int, resolution: int, patch: int, shape: tuple[int, int]
) -> np.ndarray | None:
    """The stored cameras of frame t as VGGT's pose encoding [S, 9] of the model's input images, relative to
    the first view (what the camera head is trained to predict); None when a view has no cameras."""
    from model.vggt_omega.geometry import camera_to_pose_encoding, relative_extrinsics
    from model.vggt_omega.preprocess import preprocess_intrinsics
    from pipeline.schema import FormatError

    poses, intrinsics = [], []
    for v in views:
        try:
            camera = ds.camera(episode, v)
        except FormatError as bad:
            raise BadInput(str(bad)) from None
        if camera is None or camera.intrinsics is None or camera.extrinsics is None:
            return None
        spec = ds.spec.view(v)
        poses.append(camera.extrinsics[t])
        k = camera.intrinsics[t]
        intrinsics.append(preprocess_intrinsics(k, spec.height, spec.width, resolution, patch, shape))
    extrinsics = relative_extrinsics(torch.from_numpy(np.stack(poses)).double())  # [S, 4, 4]
    k = torch.from_numpy(np.stack(intrinsics))  # [S, 3, 3]
    return camera_to_pose_encoding(extrinsics[:, :3], k, shape).numpy()  # [S, 9]


def camera_error_entry(views: list[str], pred: np.ndarray, true: np.ndarray, shape: tuple[int, int]) -> dict:
    """Per view: rotation / translation-direction error of the pair (first view, view) and the mean of both
    field-of-view errors, in degrees (model.vggt_omega.geometry.camera_errors)."""
    from model.vggt_omega.geometry import camera_errors

    errors = camera_errors(torch.from_numpy(pred), torch.from_numpy(true).float(), shape)
    return {
        "rotation_deg": {v: float(e) for v, e in zip(views[1:], errors["rotation_deg"], strict=True)},
        "translation_deg": {v: float(e) for v, e in zip(views[1:], errors["translation_deg"], strict=True)},
        "fov_deg": {v: float(e.mean()) for v, e in zip(views, errors["fov_deg"], strict=True)},
    }


def kept_points(
    result: dict[str, np.ndarray], quantile: float, max_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """(xyz [N, 3] float64, rgb [N, 3] uint8): finite points with confidence >= the frame's quantile, at most
    max_points by a deterministic stride."""
    conf = result["conf"].reshape(-1)
    xyz = result["points"].reshape(-1, 3).astype(np.float64)
    rgb = np.clip(np.rint(result["image"].reshape(-1, 3) * 255), 0, 255).astype(np.uint8)
    keep = (conf >= np.quantile(conf, quantile)) & np.isfinite(xyz).all(axis=1)
    index = np.flatnonzero(keep)
    if len(index) > max_points:
        index = index[np.linspace(0, len(index) - 1, max_points).round().astype(int)]
    return xyz[index], rgb[index]


def write_reconstruction(
    folder: Path, views: list[str], result: dict[str, np.ndarray], xyz: np.ndarray, rgb: np.ndarray
) -> None:
    """folder/colmap (cameras, images, points3D; pycolmap's binary format) and folder/points.ply."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    height, width = result["depth"].shape[1:]
    for i, view in enumerate(views):
        K, E = result["intrinsics"][i].astype(np.float64), result["extrinsics"][i].astype(np.float64)
        camera = pycolmap.Camera(
            model="PINHOLE",
            width=width,
            height=height,
            # VGGT unprojects pixel (row, col) at image coordinates (col, row); COLMAP puts pixel centres
            # at +0.5, so the principal point moves by half a pixel for the same rays
            params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5],
            camera_id=i + 1,
        )
        rec.add_camera_with_trivial_rig(camera)
        rotation = pycolmap.Rotation3d(_orthonormal(E[:, :3]))
        image = pycolmap.Image(name=f"{view}_image.png", camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(rotation, E[:, 3]))
    for p, c in zip(xyz, rgb, strict=True):
        rec.add_point3D(p, pycolmap.Track(), c)
    (folder / "colmap").mkdir()
    rec.write(str(folder / "colmap"))
    rec.export_PLY(str(folder / "points.ply"))


def _orthonormal(rotation: np.ndarray) -> np.ndarray:
    """The nearest rotation (SVD), for pycolmap's quaternion conversion of a float32 round trip."""
    u, _, vt = np.linalg.svd(rotation)
    r = u @ vt
    return r if np.linalg.det(r) > 0 else u @ np.diag([1.0, 1.0, -1.0]) @ vt


VIS_PERCENTILE = (
    98.0  # colour maps span [0, this percentile of the frame's values]: a few outliers do not blank them
)


def _colour(values: np.ndarray, top: float) -> np.ndarray:
    """[H, W] -> uint8 RGB [H, W, 3], turbo colour map of values / top (clipped)."""
    scaled = np.clip(values / max(top, 1e-12) * 255, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)[:, :, ::-1]


def _vis_top(values: np.ndarray) -> float:
    return float(np.nanpercentile(values, VIS_PERCENTILE))


def _write_png(path: Path, image: np.ndarray) -> None:
    """uint8 RGB [H, W, 3], or uint8 / uint16 [H, W] -> PNG."""
    array = image[:, :, ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(path), np.ascontiguousarray(array)):
        raise OSError(f"could not write {path}")


def write_frame(folder: Path, views: list[str], result: dict[str, np.ndarray]) -> dict[str, Any]:
    folder.mkdir(parents=True)
    depth_max = float(np.nanmax(result["depth"]))
    conf_max = float(np.nanmax(result["conf"]))
    for i, view in enumerate(views):
        depth, conf = result["depth"][i], result["conf"][i]
        _write_png(
            folder / f"{view}_image.png", np.clip(np.rint(result["image"][i] * 255), 0, 255).astype(np.uint8)
        )
        _write_png(folder / f"{view}_depth.png", np.rint(depth / depth_max * DEPTH_PNG_MAX).astype(np.uint16))
        _write_png(folder / f"{view}_depth_vis.png", _colour(depth, _vis_top(result["depth"])))
        _write_png(folder / f"{view}_conf.png", np.rint(conf / conf_max * 255).astype(np.uint8))
    return {"depth_max": depth_max, "conf_max": conf_max}


def contact_sheet(rows: list[tuple[int, dict[str, np.ndarray]]], views: list[str]) -> np.ndarray:
    """One row per frame: for each view its image, depth and confidence (colour-mapped per frame)."""
    tiles = []
    for t, result in rows:
        depth_top, conf_top = _vis_top(result["depth"]), _vis_top(result["conf"])
        row = []
        for i, view in enumerate(views):
            image = np.clip(np.rint(result["image"][i] * 255), 0, 255).astype(np.uint8)
            for label, tile in (
                (f"t={t} {view}", image),
                ("depth", _colour(result["depth"][i], depth_top)),
                ("conf", _colour(result["conf"][i], conf_top)),
            ):
                tile = np.ascontiguousarray(tile)
                cv2.putText(
                    tile, label, (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA
                )
                row.append(tile)
        tiles.append(np.concatenate(row, axis=1))
    return np.concatenate(tiles, axis=0)


def summarise_errors(episodes: dict[str, Any]) -> dict[str, Any]:
    """Per view: mean AbsRel and delta < 1.25 over the probed frames with ground truth ({} without any)."""
    per_view: dict[str, list[dict[str, float]]] = {}
    for episode in episodes.values():
        for frame in episode["frames"].values():
            for view, err in frame.get("depth_error", {}).items():
                if err is not None:
                    per_view.setdefault(view, []).append(err)
    return {
        view: {
            "frames": len(errs),
            "abs_rel": float(np.mean([e["abs_rel"] for e in errs])),
            "delta_1.25": float(np.mean([e["delta_1.25"] for e in errs])),
        }
        for view, errs in per_view.items()
    }


def summarise_camera_errors(episodes: dict[str, Any]) -> dict[str, Any]:
    """Per view: mean camera errors in degrees over the probed frames with stored cameras ({} without any);
    rotation and translation for every view but the first (the pair's reference)."""
    per_view: dict[str, dict[str, list[float]]] = {}
    for episode in episodes.values():
        for frame in episode["frames"].values():
            for metric, values in frame.get("camera_error", {}).items():
                for view, value in values.items():
                    per_view.setdefault(view, {}).setdefault(metric, []).append(value)
    return {
        view: {"frames": len(m["fov_deg"]), **{k: float(np.mean(v)) for k, v in m.items()}}
        for view, m in per_view.items()
    }


def probe(args: ProbeOptions) -> dict[str, Any]:
    from pipeline.dataset import ShardedDataset
    from pipeline.schema import FormatError

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise BadInput(f"{out} exists (pass --overwrite to replace it)")
    try:
        ds = ShardedDataset(args.dataset)
    except (FormatError, OSError) as e:
        raise BadInput(f"{args.dataset}: {e}") from None
    views = [v for v in args.views.split(",") if v] or ds.view_names
    unknown = [v for v in views if v not in ds.view_names]
    if unknown:
        raise BadInput(f"--views: {unknown} not in the dataset's views {ds.view_names}")
    plan = select_frames(args, ds.lengths)
    device = torch.device(args.device)
    model, encoder = load_model(args, device)
    patch = model.config.aggregator.patch_size
    cache = None
    resolution = args.resolution
    if args.cache is not None:
        cache = open_head_cache(args, ds, model)
        views, resolution = [cache.descriptor["target_view"]], int(cache.descriptor["resolution"])
        encoder = {**encoder, "from_cache": Path(cache.path).name, "layers": cache.layers}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    summary: dict[str, Any] = {
        **encoder,
        "dataset": Path(args.dataset).name,
        "views": views,
        "world_frame": None if cache else f"the camera of view {views[0]} at each frame",
        "resolution": resolution,
        "conf_quantile": args.conf_quantile,
        "episodes": {},
    }
    try:
        from tqdm import tqdm

        total = sum(len(f) for f in plan.values())
        bar = tqdm(total=total, desc="probe", unit="frame", disable=None)
        for episode, frames in plan.items():
            ep_dir = tmp / f"episode_{episode:06d}"
            rows, entries = [], {}
            for t in frames:
                if cache is not None:
                    result = run_cached_frame(model, cache, ds, episode, t, device)
                else:
                    try:
                        images = [ds.frame(episode, v, t) for v in views]
                    except FormatError as bad:  # names the shard, episode, view and frame
                        raise BadInput(str(bad)) from None
                    result = run_frame(model, images, resolution, device)
                folder = ep_dir / f"frame_{t:06d}"
                entry = write_frame(folder, views, result)
                errors = {}
                for i, v in enumerate(views):
                    if ds.spec.view(v).depth:  # the simulator's depth, stored at ingest
                        gt = preprocess_depth(
                            ds.depth(episode, v, t), resolution, patch, result["depth"].shape[1:]
                        )
                        errors[v] = depth_errors(result["depth"][i], gt)
                if errors:
                    entry["depth_error"] = errors
                if cache is None:  # cameras and points need every view through the model
                    shape = (int(result["depth"].shape[1]), int(result["depth"].shape[2]))
                    true = true_pose_encoding(ds, episode, views, t, resolution, patch, shape)
                    if true is not None:  # the cameras stored at ingest
                        entry["camera_error"] = camera_error_entry(views, result["pose_enc"], true, shape)
                    xyz, rgb = kept_points(result, args.conf_quantile, args.max_points)
                    write_reconstruction(folder, views, result, xyz, rgb)
                    entry["points"] = int(len(xyz))
                entries[str(t)] = entry
                rows.append((t, result))
                bar.update(1)
            _write_png(ep_dir / "contact_sheet.png", contact_sheet(rows, views))
            summary["episodes"][str(episode)] = {"key": ds.episodes[episode]["key"], "frames": entries}
        bar.close()
        summary["depth_error"] = summarise_errors(summary["episodes"])
        summary["camera_error"] = summarise_camera_errors(summary["episodes"])
        (tmp / "probe.json").write_text(json.dumps(summary, indent=1) + "\n")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(f"probe: wrote {out} ({sum(len(f) for f in plan.values())} frames, {len(plan)} episode(s))")
    for view, err in summary["depth_error"].items():
        print(
            f"probe: depth vs ground truth, {view}: AbsRel {err['abs_rel']:.3f}, delta<1.25 {err['delta_1.25']:.3f} "
            f"(median-scaled, {err['frames']} frames; {encoder['encoder']} encoder)"
        )
    for view, err in summary["camera_error"].items():
        pair = (
            f"rotation {err['rotation_deg']:.2f} deg, translation direction {err['translation_deg']:.2f} deg, "
            if "rotation_deg" in err
            else ""
        )
        print(f"probe: camera vs stored, {view}: {pair}FoV {err['fov_deg']:.2f} deg ({err['frames']} frames)")
    return summary
