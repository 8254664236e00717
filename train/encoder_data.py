"""Encoder pretraining data: one sample = the views of one timestep of a dataset episode, jointly (as
`pipeline cache-vggt` and `pipeline probe` feed them to the model), with each view's ground-truth depth and
camera taken through the model's own preprocessing.

Sample i of `GeometryFrames` is frame i // V with view order i % V (V = 1, or with `every_view_first` the
number of views: order k puts view k first, the others follow in the configured order). Items:
`images` float32 [S, 3, H, W] in [0, 1] (`preprocess_views`), `depth` float32 [S, H, W] metres in the same
frame (`preprocess_depth`, NaN = none), `intrinsics` float64 [S, 3, 3] of that input image
(`preprocess_intrinsics` of the stored fx, fy, cx, cy), `camera_to_world` float64 [S, 4, 4] (stored, OpenCV
axes). The order of samples comes from a `WindowSampler` over them (deterministic from (seed, epoch), disjoint
per rank, resumable). Every check that can fail runs when the data is opened, naming the dataset, the episode
and the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from common.contract import VGGT_PATCH_SIZE
from model.vggt_omega.preprocess import preprocess_depth, preprocess_intrinsics, preprocess_views
from pipeline.dataset import ShardedDataset
from pipeline.loader import WindowSampler
from pipeline.schema import FormatError
from train.data import DataError
from train.encoder_recipes import EncoderDataConfig

PATCH_SIZE = VGGT_PATCH_SIZE  # input sides are multiples of it


def resolve_views(ds: ShardedDataset, wanted: tuple[str, ...]) -> list[str]:
    """View names of `wanted` (names or roles; empty = every view) in that order; unknown ones raise."""
    if not wanted:
        return list(ds.view_names)
    names = []
    for item in wanted:
        if item in ds.view_names:
            names.append(item)
            continue
        by_role = [v.name for v in ds.spec.views if v.role == item]
        if not by_role:
            raise DataError(
                f"{ds.root}: data.views: no view named or with role {item!r}; views: "
                f"{[(v.name, v.role) for v in ds.spec.views]}"
            )
        names.append(by_role[0])
    if len(set(names)) != len(names):
        raise DataError(f"{ds.root}: data.views={list(wanted)} names a view twice ({names})")
    return names


@dataclass(frozen=True)
class FrameRef:
    dataset: int  # index into GeometryFrames.datasets
    episode: int
    frame: int


class GeometryFrames(Dataset):
    """The samples of every root (module docstring)."""

    def __init__(self, cfg: EncoderDataConfig) -> None:
        if not cfg.roots:
            raise DataError("data.roots is empty: give dataset directories with depth and cameras")
        self.cfg = cfg
        self.datasets: list[ShardedDataset] = []
        self.views: list[list[str]] = []
        self.frames: list[FrameRef] = []
        self._cameras: dict[tuple[int, int, str], Any] = {}  # (dataset, episode, view) -> Camera
        for d, root in enumerate(cfg.roots):
            try:
                ds = ShardedDataset(root)
            except (FormatError, OSError) as e:
                raise DataError(f"data.roots[{d}] {root}: {e}") from None
            views = resolve_views(ds, cfg.views)
            if self.views and len(views) != len(self.views[0]):
                raise DataError(
                    f"{root}: {len(views)} views {views}, data.roots[0] has {len(self.views[0])}: every sample "
                    "of a batch needs the same number of views"
                )
            self._check(d, ds, views)
            self.datasets.append(ds)
            self.views.append(views)
            for ep, length in enumerate(ds.lengths):
                self.frames += [FrameRef(d, ep, t) for t in range(0, int(length), cfg.frame_stride)]
        self.orders = len(self.views[0]) if cfg.every_view_first else 1

    def _check(self, d: int, ds: ShardedDataset, views: list[str]) -> None:
        """Depth on every view; cameras of every episode and view, finite, one row per frame (kept)."""
        for view in views:
            if not ds.spec.view(view).depth:
                raise DataError(
                    f"{ds.root}: view {view} has no ground-truth depth (ingest it with "
                    "`pipeline ingest robosuite --depth`)"
                )
        for ep in range(len(ds.episodes)):
            for view in views:
                try:
                    camera = ds.camera(ep, view)
                except FormatError as e:
                    raise DataError(str(e)) from None
                where = f"{ds.root}: episode {ds.episodes[ep]['key']}: view {view}"
                missing = [k for k in ("intrinsics", "extrinsics") if getattr(camera, k, None) is None]
                if missing:
                    raise DataError(
                        f"{where}: no camera {' / '.join(missing)} (key camera.{view}.{missing[0]}); encoder "
                        "pretraining needs both (docs/format.md, 'Cameras')"
                    )
                length = int(ds.lengths[ep])
                for key, array, shape in (
                    ("intrinsics", camera.intrinsics, (length, 4)),
                    ("extrinsics", camera.extrinsics, (length, 4, 4)),
                ):
                    if np.shape(array) != shape:
                        raise DataError(
                            f"{where}: cameras.{view}.{key} has shape {np.shape(array)}, not {shape}"
                        )
                    if not np.isfinite(array).all():
                        raise DataError(f"{where}: cameras.{view}.{key} holds non-finite values")
                self._cameras[(d, ep, view)] = camera

    def __len__(self) -> int:
        return len(self.frames) * self.orders

    def order(self, dataset: int, k: int) -> list[str]:
        """View order k of a dataset: view k first, the others after it in their configured order."""
        views = self.views[dataset]
        return views if not self.cfg.every_view_first else [views[k], *views[:k], *views[k + 1 :]]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        ref = self.frames[index // self.orders]
        ds = self.datasets[ref.dataset]
        views = self.order(ref.dataset, index % self.orders)
        resolution = self.cfg.resolution
        try:
            images = preprocess_views(
                [ds.frame(ref.episode, v, ref.frame) for v in views], resolution, PATCH_SIZE
            )
            padded = (int(images.shape[-2]), int(images.shape[-1]))
            depth = [
                preprocess_depth(ds.depth(ref.episode, v, ref.frame), resolution, PATCH_SIZE, padded)
                for v in views
            ]
        except FormatError as e:  # names the shard, episode, view and frame
            raise DataError(str(e)) from None
        intrinsics, poses = [], []
        for v in views:
            camera = self._cameras[(ref.dataset, ref.episode, v)]
            spec = ds.spec.view(v)
            k = camera.intrinsics[ref.frame]
            intrinsics.append(
                preprocess_intrinsics(k, spec.height, spec.width, resolution, PATCH_SIZE, padded)
            )
            poses.append(camera.extrinsics[ref.frame])
        return {
            "images": images,  # [S, 3, H, W]
            "depth": torch.from_numpy(np.stack(depth)),  # [S, H, W]
            "intrinsics": torch.from_numpy(np.stack(intrinsics)),  # [S, 3, 3]
            "camera_to_world": torch.from_numpy(np.stack(poses).astype(np.float64)),  # [S, 4, 4]
        }

    def describe(self) -> list[dict[str, Any]]:
        """What the run trained on (checkpoint meta, the export's note)."""
        return [
            {"root": ds.root, "views": views, "episodes": len(ds.episodes), "frames": int(ds.num_frames)}
            for ds, views in zip(self.datasets, self.views, strict=True)
        ]


def make_loader(frames: GeometryFrames, sampler: WindowSampler, cfg: EncoderDataConfig) -> DataLoader:
    """Batches of `cfg.batch_size` samples in the sampler's order (from its current position)."""
    return DataLoader(
        frames,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.num_workers,
        drop_last=True,
        generator=torch.Generator().manual_seed(cfg.seed + sampler.epoch),
    )
