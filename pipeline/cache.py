"""`pipeline cache-vggt`: frozen VGGT-Omega tokens of the target view for every cached frame.

For every episode of every dataset shard, all views of one timestep are aggregated jointly (the target
view first, so it holds the first-frame camera/register tokens), and the target view's patch tokens and
its 17 camera+register tokens at `--layer` are stored in `DIR/caches/<cache-id>/<shard>.tokens`.
Under torchrun each rank takes shards i % WORLD_SIZE (with `--executor ray` one driver hands whole shards to
encoder actors instead, pipeline.executors); a shard whose sidecar and checksum match is
skipped on rerun (resumable after a kill); `cache.json` is written once every shard is complete: by rank 0
after a gloo barrier when a torch.distributed group is (or can be) initialised, otherwise by whichever rank
finds every sidecar present after its own shards (each writes identical bytes atomically).
The encoder is injectable (`Encoder`): `load_encoder` builds the VGGT-Omega one from `--checkpoint`, or with
`--encoder embedded` the reduced, randomly initialised model of `model.vggt_omega.embedded` (no weights to
download; its tokens are random image features, not pretrained VGGT-Omega, and the descriptor says so).
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import torch
import torch.distributed as dist
import tyro
from torch import Tensor
from tqdm import tqdm

from common.contract import EMBEDDED_ENCODER, VGGT_ENCODER, VGGT_PATCH_SIZE, CacheId, build_cache_id
from common.ranks import distributed_rank
from common.typed_cli import POSITIVE_INT, check_ranges, ranged
from model.compile import COMPILE_BACKENDS
from pipeline import SCHEMA_VERSION
from pipeline.cache_format import (
    NUM_REGISTER_TOKENS,
    TokenFileReader,
    TokenFileWriter,
    dequantize,
    fidelity,
    pool_patches,
)
from pipeline.dataset import ShardedDataset
from pipeline.fsutil import (
    SHARD_NAME,
    TMP_SUFFIX,
    TOKEN_FILE_NAME,
    OutputLock,
    atomic_write_bytes,
    join,
    member,
    read_sidecar,
    recorded_file_intact,
)
from pipeline.options import (
    CACHE_DTYPE,
    CACHE_DTYPES,
    CACHE_RESOLUTION,
    CacheDtype,
    Executor,
    added_later,
    content_options,
    not_content,
)
from pipeline.schema import CACHE_DIR, FormatError, dumps, load_json
from pipeline.shards import sha256_file

if TYPE_CHECKING:
    from pipeline.executors import ActorPool

CACHE_DESCRIPTOR = "cache.json"
ENCODER_NAME = VGGT_ENCODER
ENCODERS = (VGGT_ENCODER, "embedded")  # --encoder: the checkpoint's model, or the embedded random-init one
BARRIER_TIMEOUT = datetime.timedelta(hours=24)  # a barrier waits for the slowest rank's shards


@dataclass(frozen=True)
class Encoder:
    """A frozen per-timestep encoder as the cache stage calls it."""

    encode: Callable[
        [Tensor, Any], tuple[Tensor, Tensor]
    ]  # (images [B, S, 3, H, W] in [0, 1], layer or layers)
    # -> (patch tokens [B, P, D], camera+register tokens [B, 17, D]) of view 0 (the target view); n layers:
    # [B, n P, D], [B, n 17, D], layer-major (model.vggt_omega.encode.encode_timesteps)
    depth: int  # number of layers: --layer must lie in [0, depth)
    patch_size: int = (
        VGGT_PATCH_SIZE  # pixels per patch side: the patch grid is (H / p) x (W / p), pooled by --pool
    )
    name: str = ENCODER_NAME  # first part of the cache id
    weights_sha256: str | None = None  # names the cache when there is no --checkpoint file (embedded)
    note: str | None = None  # written into the descriptor (e.g. "random init, not pretrained")


@dataclass(frozen=True)
class CacheJob:
    """One cache-vggt run as its shard functions see it, built once by run_cache_vggt from the CacheOptions:
    the encoder, the dataset, the resolved options (`opts`: the descriptor's fields) and
    where this rank writes. A Ray actor builds its own from its encoder and dataset (`_cache_shard_in_actor`)."""

    encoder: Encoder
    dataset: ShardedDataset
    opts: dict[str, Any]  # encoder, checkpoint_sha256, layer(s), view_order, pool, frame_stride, dtype...
    cache_dir: Path  # DIR/caches/<cache-id>
    device: torch.device  # where the encoder runs
    rank: int = 0  # this process's share: the dataset shards i % world == rank
    world: int = 1
    progress: bool = True  # show the frames bar

    @property
    def views(self) -> list[str]:
        """The view order every timestep is encoded in, the target view first."""
        return list(self.opts["view_order"])


@dataclasses.dataclass(frozen=True)
class CacheOptions:
    """Cache frozen VGGT-Omega tokens of the target view for every frame (`pipeline cache-vggt`). The content
    fields (all but those marked not_content) decide the cache: with the encoder's weights hash, the resolved
    layer and view order they are its descriptor (cache.json) and its id (the folder name)."""

    dataset: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DATASET")] = not_content()
    """dataset directory written by `pipeline ingest`"""
    encoder: Literal[ENCODERS] = ENCODER_NAME  # type: ignore[valid-type]
    """vggt-omega: the model of --checkpoint; embedded: the reduced VGGT-Omega aggregator with a fixed-seed
    RANDOM init (model/vggt_omega/embedded.py; no download, not pretrained)"""
    checkpoint: str | None = not_content(None)  # its sha256 is content (checkpoint_sha256)
    """VGGT-Omega checkpoint (.pt state dict or .safetensors); required with --encoder vggt-omega"""
    config: str | None = None
    """config.json of a reduced model (fixture layout); default: the config the checkpoint records (encoder
    pretraining's export), else the 1B-512 architecture"""
    target_view: str = "wrist"
    """view name, or a role (wrist / third_person)"""
    layer: Annotated[int | None, tyro.conf.arg(help_behavior_hint="(default: the last)")] = None
    """aggregator layer index"""
    layers: tuple[int, ...] | None = added_later(None)
    """several aggregator layers in one cache, one forward pass (e.g. the dense head's 4 11 17 23 and the last,
    23); stored layer-major, the training reader uses the last listed; exclusive with --layer"""
    resolution: ranged(int, 16) = CACHE_RESOLUTION
    """token budget side: (R/16)^2 patches"""
    frame_stride: POSITIVE_INT = 1
    """cache every k-th frame"""
    pool: POSITIVE_INT = 1
    """k x k average pooling of patch tokens"""
    dtype: CacheDtype = CACHE_DTYPE
    """cached value type (int8: per-token float32 scale)"""
    batch_timesteps: POSITIVE_INT = 16
    """timesteps per encoder batch"""
    device: str = not_content("auto")
    """cuda / cpu / auto"""
    compile: bool = not_content(False)
    """torch.compile the encoder's blocks (model.compile; pays on a GPU over a long run; the tokens equal eager
    ones within float rounding, as a change of --device does)"""
    compile_backend: Literal[COMPILE_BACKENDS] = not_content("inductor")  # type: ignore[valid-type]
    """torch.compile backend with --compile (aot_eager: graph capture without code generation)"""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """encoder autocast: bf16 on GPU, fp32 on CPU when auto"""
    no_progress: bool = not_content(False)
    """hide progress bars"""
    dry_run: bool = not_content(False)
    """print the projected cache size and exit"""
    executor: Executor = not_content("local")
    """local: this process (under torchrun: this rank's shards i % WORLD_SIZE); ray: encoder actors on a Ray
    cluster, fed whole shards, largest first (docs/cluster.md)"""
    ray_address: str | None = not_content(None)
    """--executor ray: the cluster to join (ray.init(address=...)); default: RAY_ADDRESS, else the latest
    cluster started on this machine, else a new local one"""
    ray_actors: ranged(int, 1, optional=True) = not_content(None)
    """--executor ray: encoder actors, each loading the encoder once (num_gpus=1 on GPU, else num_cpus=1; None:
    one per GPU of the cluster, or per CPU without GPUs)"""

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.layers is not None:
            self.__dict__["layers"] = tuple(int(x) for x in self.layers)  # frozen: set the normalised tuple
            if self.layer is not None:
                raise ValueError("give --layer or --layers, not both")
            if not self.layers or len(set(self.layers)) != len(self.layers):
                raise ValueError(f"--layers {list(self.layers)}: give distinct layer indices")
        if self.executor != "ray" and (self.ray_address is not None or self.ray_actors is not None):
            raise ValueError("--ray-address and --ray-actors need --executor ray")
        if self.executor == "ray" and self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(
                f"--device {self.device!r} with --executor ray: give auto, cpu or cuda (Ray gives each "
                "actor its own GPU)"
            )

    @property
    def progress(self) -> bool:
        return not self.no_progress


def encoder_token_dim(args: CacheOptions) -> int:
    """Token width 2D of the chosen encoder (2048 for the 1B model)."""
    from model.vggt_omega.config import AggregatorConfig

    if args.encoder == "embedded":
        from model.vggt_omega.embedded import embedded_config

        return 2 * embedded_config().embed_dim
    if args.config:
        return 2 * AggregatorConfig.from_fixture_config(load_json(args.config)).embed_dim
    if args.checkpoint:
        from model.vggt_omega.export import recorded_config

        recorded = recorded_config(args.checkpoint)  # the size encoder pretraining's export records
        if recorded is not None:
            return 2 * recorded.aggregator.embed_dim
    return 2 * AggregatorConfig().embed_dim


def frame_layout(height: int, width: int, resolution: int, pool: int) -> dict[str, Any]:
    """What cache_shards stores per frame of an HxW view: the encoder input shape (crop + balanced resize to
    (R/16)^2 patches), the patch tokens after k x k pooling (grid cropped to multiples of k, as
    pool_patches does) and the tokens per frame with the 17 camera/register tokens."""
    from model.vggt_omega.preprocess import preprocessed_shape

    h, w = preprocessed_shape(height, width, resolution)
    patches = (h // VGGT_PATCH_SIZE // pool) * (w // VGGT_PATCH_SIZE // pool)
    return {"input_shape": [h, w], "patch_tokens": patches, "tokens_per_frame": patches + NUM_REGISTER_TOKENS}


def bytes_per_frame(tokens: int, token_dim: int, dtype: str) -> int:
    """Stored value bytes per cached frame: 1 B per value + a float32 scale per token (int8), else 2 B."""
    if dtype not in CACHE_DTYPES:
        raise ValueError(f"cache dtype {dtype!r}; expected one of {CACHE_DTYPES}")
    return tokens * token_dim + tokens * 4 if dtype == "int8" else tokens * token_dim * 2


def projected_size(ds: ShardedDataset, args: CacheOptions, token_dim: int | None = None) -> dict[str, Any]:
    """Cache size from the arithmetic of docs/design.md "Storage arithmetic of caches": frames x (P + 17) x D x bytes (+ int8 scales)."""
    token_dim = encoder_token_dim(args) if token_dim is None else token_dim
    view = ds.spec.view(resolve_view_order(ds, args.target_view)[0])
    layout = frame_layout(view.height, view.width, args.resolution, args.pool)
    frames = int(sum(-(-int(n) // args.frame_stride) for n in ds.lengths))
    num_layers = len(args.layers) if args.layers else 1
    per_frame = num_layers * bytes_per_frame(layout["tokens_per_frame"], token_dim, args.dtype)
    return {
        "frames": frames,
        **layout,
        "layers": num_layers,
        "token_dim": token_dim,
        "bytes_per_frame": per_frame,
        "total_bytes": frames * per_frame,
    }


def resolve_view_order(ds: ShardedDataset, target: str) -> list[str]:
    names = ds.view_names
    if target in names:
        chosen = target
    else:
        by_role = [v.name for v in ds.spec.views if v.role == target]
        if not by_role:
            raise FormatError(
                f"{ds.root}: no view named or with role {target!r}; views: "
                f"{[(v.name, v.role) for v in ds.spec.views]}"
            )
        chosen = by_role[0]
    return [chosen] + [n for n in names if n != chosen]


def dataset_fingerprint(ds: ShardedDataset) -> str:
    h = hashlib.sha256()
    for row in ds.manifest["shards"]:
        h.update(f"{row['file']}:{row['sha256']}\n".encode())
    return h.hexdigest()


def load_encoder(args: CacheOptions, device: torch.device, autocast: torch.dtype | None) -> Encoder:
    """The VGGT-Omega aggregator of `--checkpoint` (strict load; `--config` for reduced models), or the
    embedded random-init one (`--encoder embedded`)."""
    from model.compile import compile_blocks
    from model.vggt_omega.checkpoint import load_aggregator
    from model.vggt_omega.config import AggregatorConfig
    from model.vggt_omega.encode import encode_timesteps

    if args.encoder == "embedded":
        from model.vggt_omega.embedded import EMBEDDED_NOTE, EMBEDDED_SEED, build_embedded, weights_sha256

        embedded = build_embedded(EMBEDDED_SEED, device)
        weights = weights_sha256(embedded)  # before compiling: the sha names the weights, not the wrappers
        if args.compile:
            compile_blocks(embedded, args.compile_backend)

        def encode_embedded(images: Tensor, layer: Any) -> tuple[Tensor, Tensor]:
            return encode_timesteps(embedded, images, layer, 0, autocast)  # [B, P, D], [B, 17, D]

        return Encoder(
            encode_embedded,
            embedded.config.depth,
            embedded.config.patch_size,
            name=EMBEDDED_ENCODER,
            weights_sha256=weights,
            note=EMBEDDED_NOTE.format(seed=EMBEDDED_SEED),
        )
    config = None
    if args.config:
        config = AggregatorConfig.from_fixture_config(load_json(args.config))
    model = load_aggregator(args.checkpoint, config, device=device)  # without --config: the recorded one
    if args.compile:
        compile_blocks(model, args.compile_backend)

    def encode(images: Tensor, layer: Any) -> tuple[Tensor, Tensor]:
        return encode_timesteps(model, images, layer, 0, autocast)  # [B, P, D], [B, 17, D]

    from model.vggt_omega.export import recorded_note

    return Encoder(encode, model.config.depth, model.config.patch_size, note=recorded_note(args.checkpoint))


def encode_episode(job: CacheJob, episode_index: int, bar) -> tuple[torch.Tensor, torch.Tensor]:
    """-> patch [F, P', D], registers [F, 17, D] (float32, CPU) for frames 0, s, 2s, ..."""
    from model.vggt_omega.preprocess import preprocess_views

    encoder, ds, views, opts = job.encoder, job.dataset, job.views, job.opts
    length = int(ds.lengths[episode_index])
    frames = list(range(0, length, opts["frame_stride"]))
    patches, registers = [], []
    for start in range(0, len(frames), opts["batch_timesteps"]):
        batch = frames[start : start + opts["batch_timesteps"]]
        images = torch.stack(
            [
                preprocess_views(
                    [ds.frame(episode_index, v, t) for v in views], opts["resolution"], encoder.patch_size
                )
                for t in batch
            ]
        ).to(job.device)  # [B, S, 3, H, W]
        layers = opts.get("layers") or [opts["layer"]]
        patch, reg = encoder.encode(
            images, layers if "layers" in opts else opts["layer"]
        )  # [B, nP, D], [B, n17, D]
        grid_h, grid_w = images.shape[-2] // encoder.patch_size, images.shape[-1] // encoder.patch_size
        per_layer = patch.float().unflatten(1, (len(layers), -1))  # [B, n, P, D]: pooled layer by layer
        patch = torch.cat(
            [pool_patches(per_layer[:, i], grid_h, grid_w, opts["pool"])[0] for i in range(len(layers))], 1
        )
        patches.append(patch.cpu())
        registers.append(reg.float().cpu())
        bar.update(len(batch))
    return torch.cat(patches), torch.cat(registers)


def shard_sidecar(cache_dir: Path, shard_file: str) -> Path:
    return cache_dir / (Path(shard_file).stem + ".tokens.json")


def shard_complete(cache_dir: Path, shard_file: str) -> bool:
    side = shard_sidecar(cache_dir, shard_file)
    meta = read_sidecar(side)
    return meta is not None and recorded_file_intact(
        str(cache_dir), meta.get("file"), TOKEN_FILE_NAME, str(side), meta["sha256"]
    )


def run_cache_vggt(
    args: CacheOptions, encoder: Encoder | None = None, pool: ActorPool | None = None
) -> dict[str, Any]:
    """Cache this rank's shards, then write `cache.json` when every shard is complete. `encoder` replaces
    the VGGT-Omega model of `--checkpoint` (whose sha256 still names the cache). With `--executor ray` the
    shards are encoded by the actors of `pool` (opened here: pipeline.executors.ActorPool runs
    `_cache_shard_in_actor` on each)."""
    if args.executor == "ray" and pool is None:
        from pipeline.executors import ActorPool, ray_connection

        with ray_connection(args.ray_address):
            pool = ActorPool(args.device, args.ray_actors)
            try:
                return run_cache_vggt(args, encoder, pool)
            finally:
                pool.close()
    ds = ShardedDataset(args.dataset)
    if ds.fs is not None:
        raise FormatError("cache-vggt writes beside the dataset: give a local dataset path")
    device = torch.device(
        "cuda"
        if args.device == "auto" and torch.cuda.is_available()
        else ("cpu" if args.device == "auto" else args.device)
    )
    if device.type == "cuda" and device.index is None and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))  # one GPU per torchrun rank
    if pool is not None:
        device = pool.device  # the actors' device: cuda when the cluster has GPUs (auto), else cpu
    precision = args.precision if args.precision != "auto" else ("bf16" if device.type == "cuda" else "fp32")
    autocast = torch.bfloat16 if precision == "bf16" else None
    views = resolve_view_order(ds, args.target_view)
    embedded = args.encoder == "embedded"
    if not embedded and not args.checkpoint:
        raise ValueError(
            "cache-vggt: --checkpoint is required with --encoder vggt-omega (or use --encoder embedded)"
        )
    if embedded and args.checkpoint:
        raise ValueError(
            "cache-vggt: --encoder embedded takes no --checkpoint (its weights are built from a seed)"
        )
    if pool is not None:  # the actors load the encoder; the driver gets its description
        info = pool.start(functools.partial(_actor_state, args, autocast, encoder), _describe_encoder)
        encoder = Encoder(_encoded_by_actors, **info)
    elif encoder is None:
        encoder = load_encoder(args, device, autocast)
    if encoder.note:
        print(f"[cache-vggt] {encoder.note}", file=sys.stderr, flush=True)
    layers = list(args.layers) if args.layers is not None else None
    layer = layers[-1] if layers else (encoder.depth - 1 if args.layer is None else args.layer)
    for i in layers or [layer]:
        if not 0 <= i < encoder.depth:
            raise ValueError(f"--{'layers' if layers else 'layer'} {i} outside [0, {encoder.depth})")
    content = content_options(args)  # without --layers: the descriptor single-layer caches always had
    opts = {
        "encoder": encoder.name,
        "encoder_note": encoder.note,
        "checkpoint_sha256": encoder.weights_sha256 or sha256_file(args.checkpoint),
        "layer": layer,
        **({"layers": layers} if layers else {}),
        "resolution": args.resolution,
        "target_view": views[0],
        "view_order": views,
        "pool": args.pool,
        "frame_stride": args.frame_stride,
        "dtype": args.dtype,
        "batch_timesteps": args.batch_timesteps,
        "precision": precision,
        "dataset_fingerprint": dataset_fingerprint(ds),
        "options": content,  # the content fields of CacheOptions as given (the above: resolved)
    }
    cid = CacheId(
        encoder=encoder.name,
        weights=opts["checkpoint_sha256"][:12],
        layers=tuple(layers or [layer]),
        resolution=args.resolution,
        target_view=views[0],
        pool=args.pool,
        frame_stride=args.frame_stride,
        dtype=args.dtype,
    )
    cache_dir = Path(ds.path) / CACHE_DIR / build_cache_id(cid)
    rank, world = distributed_rank() if pool is None else (0, 1)  # Ray: one driver, whatever RANK/SLURM_* say
    job = CacheJob(encoder, ds, opts, cache_dir, device, rank, world, args.progress)
    group = process_group(world)
    new_parent = not cache_dir.parent.exists()  # caches/ itself: the lock file lives there while the run does
    try:
        with OutputLock.beside(cache_dir, f"cache {cache_dir}", "choose other cache options", rank, world):
            if not write_rank_shards(job, group, pool):
                return {"complete": False, "cache_dir": str(cache_dir), "rank": rank}
    finally:
        if new_parent and cache_dir.parent.is_dir() and not any(cache_dir.parent.iterdir()):
            cache_dir.parent.rmdir()  # a failed first cache leaves no empty caches/ behind
        if group == "created":
            dist.destroy_process_group()
    descriptor = load_json(cache_dir / CACHE_DESCRIPTOR)
    return {"complete": True, "cache_dir": str(cache_dir), "rank": rank, **descriptor}


def write_rank_shards(job: CacheJob, group: str | None, pool: ActorPool | None = None) -> bool:
    """This rank's shards, then `cache.json`: True when it exists. On a failure before any shard is
    complete, the directories this call created are removed again."""
    ds, opts, cache_dir, rank = job.dataset, job.opts, job.cache_dir, job.rank
    created = [d for d in (cache_dir.parent, cache_dir) if not d.exists()]
    cache_dir.mkdir(parents=True, exist_ok=True)
    try:
        cache_shards(job, pool)
    except BaseException:
        for d in reversed(created):  # leave nothing behind when no shard was completed
            if d.exists() and not any(d.iterdir()):
                d.rmdir()
        raise
    rows = ds.manifest["shards"]
    if group is None:  # file fallback: whoever finds every sidecar writes (identical bytes, atomic)
        return write_descriptor(ds, opts, cache_dir)
    dist.barrier()  # every rank's shards are complete
    if rank == 0:
        write_descriptor(ds, opts, cache_dir)
    dist.barrier()  # every rank returns after rank 0 wrote cache.json
    missing = [r["file"] for r in rows if not shard_sidecar(cache_dir, r["file"]).exists()]
    if missing:
        raise FormatError(f"{cache_dir}: no sidecar for shards {missing} after every rank finished")
    return True


def process_group(world: int) -> str | None:
    """ "existing" / "created" when a torch.distributed group coordinates the ranks, None for the file
    fallback (one process, or no torchrun rendezvous variables MASTER_ADDR / MASTER_PORT)."""
    if world == 1 or not dist.is_available():
        return None
    if dist.is_initialized():
        return "existing"
    if "MASTER_ADDR" in os.environ and "MASTER_PORT" in os.environ:
        dist.init_process_group("gloo", timeout=BARRIER_TIMEOUT)
        return "created"
    return None


def cache_shards(job: CacheJob, pool: ActorPool | None = None) -> None:
    """Encode the shards i % world == rank that are not complete yet; each ends with its sidecar (with
    `pool`, every shard not complete yet, by the pool's actors)."""
    ds, cache_dir = job.dataset, job.cache_dir
    mine = [r for i, r in enumerate(ds.manifest["shards"]) if i % job.world == job.rank]
    todo = []
    for r in mine:
        remove_shard_temporaries(cache_dir, r["file"])
        if not shard_complete(cache_dir, r["file"]):
            todo.append(r)
    by_shard: dict[str, list[int]] = {}
    for e in ds.episodes:
        by_shard.setdefault(e["shard"], []).append(e["episode_index"])
    stride = job.opts["frame_stride"]
    total = sum(-(-int(ds.lengths[i]) // stride) for r in todo for i in by_shard[r["file"]])
    bar = tqdm(total=total, desc=f"cache-vggt rank {job.rank}", unit="frame", disable=not job.progress)
    if pool is not None:  # Ray: the actors take the shards, most frames first
        stems = [Path(r["file"]).stem for r in todo]
        pool.run(
            _cache_shard_in_actor,
            [(job.opts, cache_dir, r, by_shard[r["file"]]) for r in todo],
            [int(r["frames"]) for r in todo],
            [functools.partial(remove_shard_temporaries, cache_dir, r["file"]) for r in todo],
            [(cache_dir, f"{stem}.tokens", f"{stem}.tokens") for stem in stems],
            [f"cache-vggt of {r['file']}" for r in todo],
            bar,
        )
    else:
        for r in todo:
            cache_shard(job, r, by_shard[r["file"]], bar)
    bar.close()


def remove_shard_temporaries(cache_dir: Path, shard_file: str) -> None:
    """Remove the temporaries a killed attempt at one shard left (`.<shard>.tokens*` + TMP_SUFFIX)."""
    for p in cache_dir.glob(f".{Path(shard_file).stem}.tokens*{TMP_SUFFIX}"):
        p.unlink()


def cache_shard(job: CacheJob, row: dict[str, Any], episodes: list[int], bar) -> None:
    """Encode one dataset shard (manifest `row`, its `episodes`) into `<shard>.tokens` (temporary name,
    rename) and write its sidecar last: the per-shard function of every executor."""
    ds, cache_dir = job.dataset, job.cache_dir
    name = Path(row["file"]).stem + ".tokens"
    writer = TokenFileWriter(str(cache_dir / f".{name}{TMP_SUFFIX}"), job.opts["dtype"])
    errors = []
    try:
        for ep in sorted(episodes, key=lambda i: ds.episodes[i]["position"]):
            patch, reg = encode_episode(job, ep, bar)
            if not errors:
                errors.append(fidelity(torch.cat([reg, patch], dim=1)[:4], job.opts["dtype"]))
            writer.add_episode(ds.episodes[ep]["key"], int(ds.lengths[ep]), patch, reg)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    os.replace(writer.path, cache_dir / name)
    meta = {
        "file": name,
        "shard": row["file"],
        "sha256": sha256_file(cache_dir / name),
        "bytes": (cache_dir / name).stat().st_size,
        "fidelity": errors[0] if errors else None,
        "patch_shape": list(patch.shape[1:]) if errors else None,
        "rank": job.rank,
        "world_size": job.world,
    }
    atomic_write_bytes(shard_sidecar(cache_dir, row["file"]), dumps(meta))


def _actor_state(
    args: CacheOptions, autocast: torch.dtype | None, encoder: Encoder | None, device: torch.device
) -> tuple[Encoder, ShardedDataset]:
    """What each encoder actor of `--executor ray` builds once: the encoder (`encoder` when one was injected,
    else the one of the options) and the dataset."""
    loaded = encoder if encoder is not None else load_encoder(args, device, autocast)
    return loaded, ShardedDataset(args.dataset)


def _describe_encoder(state: tuple[Encoder, ShardedDataset]) -> dict[str, Any]:
    """The fields of an actor's encoder the driver names and describes the cache with (all but `encode`)."""
    encoder = state[0]
    return {f.name: getattr(encoder, f.name) for f in dataclasses.fields(encoder) if f.name != "encode"}


def _encoded_by_actors(images: Any, layer: Any) -> Any:
    raise RuntimeError("with --executor ray the encoder runs in the actors of pipeline.executors.ActorPool")


def _cache_shard_in_actor(
    state: tuple[Encoder, ShardedDataset],
    device: torch.device,
    opts: dict[str, Any],
    cache_dir: Path,
    row: dict[str, Any],
    episodes: list[int],
    bar,
) -> None:
    """cache_shard on an encoder actor, with the actor's encoder and dataset (rank 0 of 1: one driver)."""
    encoder, dataset = state
    cache_shard(CacheJob(encoder, dataset, opts, cache_dir, device), row, episodes, bar)


def write_descriptor(ds: ShardedDataset, opts: dict[str, Any], cache_dir: Path) -> bool:
    """Write `cache.json` from the shard sidecars (atomic); False when a sidecar is missing."""
    rows = ds.manifest["shards"]
    if not all(shard_sidecar(cache_dir, r["file"]).exists() for r in rows):
        return False
    metas = [load_json(shard_sidecar(cache_dir, r["file"])) for r in rows]
    fid = [m["fidelity"] for m in metas if m["fidelity"]]
    patch_shape = next(m["patch_shape"] for m in metas if m["patch_shape"])
    descriptor = {
        "schema_version": SCHEMA_VERSION,
        "cache_id": cache_dir.name,
        **opts,
        "num_patch_tokens": patch_shape[0] // len(opts.get("layers") or [opts["layer"]]),  # per layer
        "num_register_tokens": NUM_REGISTER_TOKENS,
        "token_dim": patch_shape[1],
        "episodes": len(ds.episodes),
        "frames": ds.num_frames,
        "files": [
            {"shard": m["shard"], "file": m["file"], "sha256": m["sha256"], "bytes": m["bytes"]}
            for m in metas
        ],
        "fidelity": {
            "sample": "first 4 cached frames of each shard (17 + P tokens each)",
            "max_abs_error": max(f["max_abs_error"] for f in fid),
            "relative_rms_error": float(np.mean([f["relative_rms_error"] for f in fid])),
            "mean_cosine": float(np.mean([f["mean_cosine"] for f in fid])),
        },
    }
    atomic_write_bytes(cache_dir / CACHE_DESCRIPTOR, dumps(descriptor))
    return True


class TokenCache:
    """Attaches a cache directory to `WindowDataset` (implements pipeline.loader.WindowCache).

    Frame t of an episode maps to cached frame floor(t / stride); a window holds cached frames
    k0 .. k0 + T (patch tokens) and k0 .. k0 + T - 1 (registers), padded past the episode end by repeating
    the last frame, with `wm.is_pad` marking the padded patch positions.
    """

    def __init__(self, dataset: ShardedDataset, cache: str):
        self.dataset = dataset
        path = cache if "/" in cache else join(dataset.path, CACHE_DIR, cache)
        self.path = path
        self.descriptor = load_json(join(path, CACHE_DESCRIPTOR), dataset.fs)
        d = self.descriptor
        if d["dataset_fingerprint"] != dataset_fingerprint(dataset):
            raise FormatError(f"{path}: cache was built from another dataset (shard checksums differ)")
        if d["episodes"] != len(dataset.episodes) or d["frames"] != dataset.num_frames:
            raise FormatError(
                f"{path}: cache has {d['episodes']} episodes / {d['frames']} frames, dataset has "
                f"{len(dataset.episodes)} / {dataset.num_frames}"
            )
        self.dtype, self.stride = d["dtype"], d["frame_stride"]
        self.layer = d["layer"]  # the trainer checks it against model.vggt_layer
        self.layers = list(d.get("layers") or [d["layer"]])  # a multi-layer cache stores these, layer-major
        self.num_patch_tokens = int(d["num_patch_tokens"])  # per layer
        self.episode_lengths = dataset.lengths.copy()  # of the dataset this cache was verified against
        where = join(path, CACHE_DESCRIPTOR)
        self._files = {}
        for i, f in enumerate(d["files"]):
            member(dataset.path, f.get("shard"), SHARD_NAME, f"{where} files[{i}].shard", dataset.fs)
            self._files[f["shard"]] = member(
                path, f.get("file"), TOKEN_FILE_NAME, f"{where} files[{i}].file", dataset.fs
            )
        self._readers: dict[str, TokenFileReader] = {}

    def _reader(self, shard: str) -> TokenFileReader:
        if shard not in self._readers:
            self._readers[shard] = TokenFileReader(self._files[shard], self.dataset.fs)
        return self._readers[shard]

    def _array(self, reader, position, name, start, count):
        values = reader.frames(position, name, start, count)
        scale = reader.frames(position, f"{name}_scale", start, count) if self.dtype == "int8" else None
        return dequantize(values, scale, self.dtype)

    def read_window(self, episode_index: int, frame_index: int, horizon: int) -> dict[str, torch.Tensor]:
        ep = self.dataset.episodes[episode_index]
        reader = self._reader(ep["shard"])
        meta = reader.footer["episodes"][ep["position"]]
        if meta["key"] != ep["key"]:
            raise FormatError(
                f"{reader.path}: episode {ep['position']} is {meta['key']}, index says {ep['key']}"
            )
        num = meta["frames"]
        k0 = frame_index // self.stride
        wanted = np.arange(k0, k0 + horizon + 1)  # [T+1]
        is_pad = wanted >= num
        count = int(min(num, k0 + horizon + 1) - k0)
        patch = self._layer(self._array(reader, ep["position"], "patch", k0, count), self.layer)  # [n, P, D]
        reg = self._layer(
            self._array(reader, ep["position"], "registers", k0, count), self.layer
        )  # [n, 17, D]
        idx = torch.from_numpy(np.minimum(wanted, num - 1) - k0)
        return {
            "wm.patch_tokens": patch[idx],  # [T+1, P, D]
            "wm.register_tokens": reg[idx[:horizon]],  # [T, 17, D]
            "wm.is_pad": torch.from_numpy(is_pad),  # [T+1]
        }

    def _layer(self, tokens: torch.Tensor, layer: int) -> torch.Tensor:
        """[n, L x N, D] stored tokens -> [n, N, D] of one layer (a single-layer cache: unchanged)."""
        if len(self.layers) == 1:
            return tokens
        width = tokens.shape[1] // len(self.layers)
        at = self.layers.index(layer)
        return tokens[:, at * width : (at + 1) * width]

    def read_layers(
        self, episode_index: int, frame_index: int, layers: list[int] | None = None
    ) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
        """Cached frame `frame_index` (a multiple of the stride) of an episode: layer -> (patch tokens [P, D],
        camera+register tokens [17, D]) for `layers` (default: all stored). A layer the cache lacks raises
        FormatError naming what it holds."""
        layers = self.layers if layers is None else layers
        missing = [i for i in layers if i not in self.layers]
        if missing:
            raise FormatError(
                f"{self.path}: the cache holds layers {self.layers}; layers {missing} are missing"
            )
        ep = self.dataset.episodes[episode_index]
        if frame_index % self.stride or not 0 <= frame_index < int(self.dataset.lengths[episode_index]):
            raise FormatError(
                f"{self.path}: frame {frame_index} of episode {episode_index} is not cached (stride {self.stride}, "
                f"{int(self.dataset.lengths[episode_index])} frames)"
            )
        reader = self._reader(ep["shard"])
        k = frame_index // self.stride
        patch = self._array(reader, ep["position"], "patch", k, 1)
        reg = self._array(reader, ep["position"], "registers", k, 1)
        return {i: (self._layer(patch, i)[0], self._layer(reg, i)[0]) for i in layers}


def open_cache(path: str, dataset: ShardedDataset | str | None = None) -> TokenCache:
    """Open a cache directory `<dataset>/caches/<cache-id>`; the dataset defaults to the directory two
    levels up (where `pipeline cache-vggt` writes it). Raises FormatError when they do not belong together."""
    if dataset is None:
        dataset = str(Path(path).resolve().parent.parent)
    if isinstance(dataset, str):
        dataset = ShardedDataset(dataset)
    return TokenCache(dataset, str(path))
