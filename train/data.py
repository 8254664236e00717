"""Training data: window datasets (+ VGGT caches) of one or more dataset dirs, a weighted mixture sampler
with the WindowSampler's resumable state, and checks that fail before any step on bad input."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader

from pipeline.loader import TrainingCache, WindowDataset, WindowSampler, mixture_loader, window_loader
from pipeline.schema import FormatError
from train.recipes import DataConfig

PROBE_EPISODES = 8  # episodes whose last window is read to check a cache against the dataset


class DataError(ValueError):
    """The dataset or cache is missing or does not fit the dataset/model."""


class MixtureSampler(WindowSampler):
    """WindowSampler over concatenated datasets whose epoch order draws windows by dataset weight.

    Per epoch (seed, epoch) fix one global order of `num_samples` indices: the dataset of each position is
    drawn with the weights, and within a dataset windows follow its own shuffled order (cycling if drawn
    more often than it has windows). Rank slicing, `advance`, state and resharding are the base class's.
    """

    def __init__(self, sizes: list[int], weights: list[float], **kwargs):
        super().__init__(int(sum(sizes)), **kwargs)
        self.sizes = list(sizes)
        self.weights = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))

    def _order(self) -> np.ndarray:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        which = torch.multinomial(torch.as_tensor(self.weights), self.num_samples, True, generator=g).numpy()
        offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        perm = np.empty(self.num_samples, dtype=np.int64)
        for d, size in enumerate(self.sizes):
            slots = np.flatnonzero(which == d)
            local = torch.randperm(size, generator=g).numpy() if self.shuffle else np.arange(size)
            perm[slots] = offsets[d] + local[np.arange(len(slots)) % size]
        perm = perm[self.offset :]
        if self.drop_last:
            perm = perm[: len(perm) - len(perm) % self.world_size]
        return perm[self.rank :: self.world_size]


def fit_model_config(model_cfg, spec, descriptor: dict[str, Any] | None) -> tuple[Any, list[str]]:
    """A copy of `model_cfg` whose data-given sizes come from the data (torchtitan's update_from_config):
    state/action dims from the dataset spec, patch count / token width / register count / VGGT layer from
    the cache descriptor. Returns (config, one note per changed field)."""
    fitted = copy.deepcopy(model_cfg)
    notes: list[str] = []

    def put(obj, name: str, value, label: str, source: str) -> None:
        old = getattr(obj, name)
        if old != value:
            setattr(obj, name, value)
            notes.append(f"{label}: {old} -> {value} (from the {source})")

    put(fitted, "state_dim", len(spec.state_names), "model.state_dim", "dataset spec")
    put(fitted, "action_dim", len(spec.action_names), "model.action_dim", "dataset spec")
    if descriptor:
        wm = fitted.world_model
        put(wm, "num_patches", int(descriptor["num_patch_tokens"]), "model.world_model.num_patches", "cache")
        put(wm, "token_dim", int(descriptor["token_dim"]), "model.world_model.token_dim", "cache")
        put(
            wm,
            "num_registers",
            int(descriptor["num_register_tokens"]),
            "model.world_model.num_registers",
            "cache",
        )
        put(fitted, "vggt_layer", int(descriptor["layer"]), "model.vggt_layer", "cache")
    return type(fitted)(**{f: getattr(fitted, f) for f in fitted.__dataclass_fields__}), notes


@dataclass
class TrainData:
    dataset: torch.utils.data.Dataset
    sampler: WindowSampler
    stats: dict[str, Any]  # normalisation statistics (of the first root)
    has_cache: bool
    state_dim: int
    action_dim: int
    views: list[str]
    spec: dict[str, Any] = field(
        default_factory=dict
    )  # dataset.json `spec` of the first root, notes included
    model_cfg: Any = None  # the model config the data was checked against (fitted to the data when asked)
    notes: list[str] = field(default_factory=list)  # what fitting changed


def orientation_of(spec) -> str:
    """How a dataset's images are oriented: `notes.orientation`, else "upright" (docs/format.md's default)."""
    return str(spec.notes.get("orientation", "upright"))


def open_cache_dir(path: str, root: str | None = None) -> TrainingCache:
    """A cache directory through `pipeline.cache.open_cache(path, root)`, which refuses a cache built from
    another dataset than `root` (shard checksums)."""
    if not Path(path).exists():
        raise DataError(f"data.caches: cache directory {path} does not exist")
    from pipeline.cache import open_cache  # torch-heavy module: imported when a cache is opened

    try:
        return open_cache(path, root)
    except (FormatError, FileNotFoundError) as e:
        raise DataError(f"data.caches: {path}: {e}") from e


def check_cache(
    cache: TrainingCache, ds: WindowDataset, model_cfg, where: str, role: str | None = None
) -> None:
    """Counts, shapes, encoder, target-view role and frame stride of a cache against the dataset and the model
    config. `role`: the view role the cache must be of (default: model.target_view)."""
    lengths = ds.data.lengths
    descriptor = cache.descriptor
    stride = int(descriptor.get("frame_stride", 1))
    if stride != 1:
        raise DataError(
            f"{where}: cache has frame_stride={stride}: each world-model step would span {stride} frames "
            "while each latent action A_t and action step spans one, and no mapping between them is "
            "defined; rebuild the cache with `pipeline cache-vggt --frame-stride 1`"
        )
    want = role or model_cfg.target_view
    if "target_view" in descriptor:
        try:
            have = ds.data.spec.view(descriptor["target_view"]).role
        except KeyError as e:
            raise DataError(
                f"{where}: cache target view {descriptor['target_view']!r} is not a view of "
                f"{ds.data.root} ({e})"
            ) from e
        if want == "mixed":
            raise DataError(
                f"{where}: model.target_view='mixed' needs a wrist and a third-person cache per root: "
                "data.caches=<wrist caches> and data.third_person_caches=<third-person caches>"
            )
        if have != want:
            raise DataError(
                f"{where}: cache is of view {descriptor['target_view']!r} (role {have!r}), "
                f"the model's world-model target is {want!r} (model.target_view)"
            )
    theirs = np.asarray(cache.episode_lengths)
    if theirs.shape != lengths.shape or (theirs != lengths).any():
        raise DataError(
            f"{where}: cache has {len(theirs)} episodes / {int(theirs.sum())} frames, dataset "
            f"{ds.data.root} has {len(lengths)} / {int(lengths.sum())}"
        )
    if int(cache.layer) != model_cfg.vggt_layer:
        raise DataError(
            f"{where}: cache is of VGGT layer {cache.layer}, model.vggt_layer={model_cfg.vggt_layer}"
        )
    T, wm = ds.horizon, model_cfg.world_model
    probe = np.unique(np.linspace(0, len(lengths) - 1, min(PROBE_EPISODES, len(lengths))).round().astype(int))
    for ep in probe.tolist():
        t = int(lengths[ep]) - 1
        try:
            out = cache.read_window(ep, t, T)
        except (IndexError, KeyError, ValueError) as e:
            raise DataError(
                f"{where}: cache cannot read episode {ep} frame {t} of {ds.data.root} ({e})"
            ) from e
        expected = {
            "wm.patch_tokens": (T + 1, wm.num_patches, wm.token_dim),
            "wm.register_tokens": (T, wm.num_registers, wm.token_dim),
            "wm.is_pad": (T + 1,),
        }
        for key, shape in expected.items():
            if key not in out:
                raise DataError(f"{where}: cache window has no {key!r} (keys: {sorted(out)})")
            if tuple(out[key].shape) != shape:
                raise DataError(
                    f"{where}: {key} of episode {ep} has shape {tuple(out[key].shape)}, model expects "
                    f"{shape} (world_model.num_patches/token_dim, horizon)"
                )
        pad = np.asarray(out["wm.is_pad"]).astype(bool)
        if pad[0] or not pad[1:].all():
            raise DataError(
                f"{where}: wm.is_pad of the last frame of episode {ep} (length {lengths[ep]}) is "
                f"{pad.astype(int).tolist()}; expected [0, 1, ...]: cache frame counts differ"
            )


def build_data(
    cfg: DataConfig,
    model_cfg,
    rank: int,
    world_size: int,
    caches: list[TrainingCache] | None = None,
    fit: bool = False,
) -> TrainData:
    """Datasets, caches and sampler of a run; raises DataError naming the bad root/cache. With `fit`, the
    model's data-given sizes are taken from the first root and its cache (`fit_model_config`) and every
    other root/cache is checked against them."""
    if not cfg.roots:
        raise DataError("data.roots is empty: pass --data.roots=<dataset dir>[,<dir>...]")
    mixed = model_cfg.target_view == "mixed"
    if caches is None:
        caches = (
            [open_cache_dir(p, r) for p, r in zip(cfg.caches, cfg.roots, strict=False)] if cfg.caches else []
        )
        if cfg.third_person_caches:
            if not mixed:
                raise DataError(
                    "data.third_person_caches is set but model.target_view="
                    f"{model_cfg.target_view!r} (it is for target_view='mixed')"
                )
            third = [open_cache_dir(p, r) for p, r in zip(cfg.third_person_caches, cfg.roots, strict=False)]
            caches = [{"wrist": w, "third_person": t} for w, t in zip(caches, third, strict=True)]
    if caches and len(caches) != len(cfg.roots):
        raise DataError(f"{len(caches)} caches for {len(cfg.roots)} data.roots")
    if mixed and caches and not all(isinstance(c, dict) for c in caches):
        raise DataError(
            "model.target_view='mixed' needs a wrist and a third-person cache per root: "
            "data.caches=<wrist caches> and data.third_person_caches=<third-person caches>"
        )
    if cfg.require_cache and not caches:
        raise DataError("data.require_cache=true but no VGGT cache is attached (data.caches is empty)")
    datasets, notes = [], []
    for i, root in enumerate(cfg.roots):
        if "://" not in root and not Path(root).is_dir():
            raise DataError(f"data.roots[{i}]: dataset directory {root} does not exist")
        try:
            ds = WindowDataset(
                root,
                horizon=model_cfg.horizon,
                views=list(model_cfg.views) if model_cfg.views else None,
                cache=caches[i] if caches else None,
                decode_threads=cfg.decode_threads,
                decode_device=cfg.decode_device,
            )
        except (FormatError, FileNotFoundError, KeyError, ValueError) as e:
            raise DataError(f"data.roots[{i}]: {root} is not a readable dataset directory ({e})") from e
        by_role = (caches[i] if isinstance(caches[i], dict) else {None: caches[i]}) if caches else {}
        if fit and i == 0:
            descriptor = getattr(next(iter(by_role.values())), "descriptor", None) if by_role else None
            model_cfg, notes = fit_model_config(model_cfg, ds.data.spec, descriptor)
        for role, cache in by_role.items():
            name = "data.caches" if role in (None, "wrist") else "data.third_person_caches"
            check_cache(cache, ds, model_cfg, f"{name}[{i}] (for {root})", role)
        datasets.append(ds)
    first = datasets[0]
    for i, ds in enumerate(datasets[1:], 1):
        if ds.views != first.views or ds.data.spec.state_names != first.data.spec.state_names:
            raise DataError(
                f"data.roots[{i}] ({ds.data.root}) has views {ds.views} / state "
                f"{len(ds.data.spec.state_names)}-d; data.roots[0] has {first.views} / "
                f"{len(first.data.spec.state_names)}-d"
            )
        if orientation_of(ds.data.spec) != orientation_of(first.data.spec):
            raise DataError(
                f"data.roots[{i}] ({ds.data.root}) stores images {orientation_of(ds.data.spec)!r}; "
                f"data.roots[0] ({first.data.root}) stores them {orientation_of(first.data.spec)!r} "
                "(spec.notes.orientation): re-ingest one of them with the other --orientation"
            )
    spec = first.data.spec
    state_dim, action_dim = len(spec.state_names), len(spec.action_names)
    if (state_dim, action_dim) != (model_cfg.state_dim, model_cfg.action_dim):
        raise DataError(
            f"data.roots[0] ({first.data.root}) has state {state_dim}-d / action {action_dim}-d, "
            f"model.state_dim={model_cfg.state_dim} / model.action_dim={model_cfg.action_dim}"
        )
    sizes = [len(ds) for ds in datasets]
    kw = {"seed": cfg.seed, "rank": rank, "world_size": world_size, "drop_last": True}
    if len(datasets) == 1:
        sampler: WindowSampler = WindowSampler(sizes[0], **kw)
        dataset: torch.utils.data.Dataset = first
    else:
        sampler = MixtureSampler(sizes, list(cfg.weights) or [float(s) for s in sizes], **kw)
        dataset = ConcatDataset(datasets)
    return TrainData(
        dataset,
        sampler,
        first.data.stats,
        bool(caches),
        state_dim,
        action_dim,
        first.views,
        copy.deepcopy(first.data.descriptor["spec"]),
        model_cfg,
        notes,
    )


def make_loader(data: TrainData, cfg: DataConfig, generator: torch.Generator | None = None) -> DataLoader:
    """A fresh DataLoader over the sampler's current position (call again after set_epoch/load_state)."""
    extra: dict[str, Any] = {"prefetch_factor": cfg.prefetch_factor} if cfg.num_workers > 0 else {}
    if isinstance(data.dataset, WindowDataset):  # one dataset: whole batches built in one pass
        return window_loader(
            data.dataset,
            data.sampler,
            cfg.batch_size,
            drop_last=True,
            num_workers=cfg.num_workers,
            generator=generator,
            **extra,
        )
    return mixture_loader(  # several datasets: per-window items, collated in one buffer
        data.dataset,
        data.sampler,
        cfg.batch_size,
        drop_last=True,
        num_workers=cfg.num_workers,
        generator=generator,
        **extra,
    )
