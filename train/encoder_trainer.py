"""The encoder pretraining loop: samples -> normalised targets -> VGGT-Omega forward -> VGGT's losses ->
backward -> non-finite check -> clip -> AdamW -> schedule -> metrics -> checkpoint, then the export. Every rank
runs the same code (DDP over the torchrun processes, gloo on CPU).

Checkpoints are the main trainer's (train/checkpoint.py: DCP model + optimizer, per-rank RNG, meta.json with
the scheduler and the sampler position), so a resume continues the exact run. When the run reaches `steps`,
rank 0 writes <out_dir>/encoder.safetensors (model/vggt_omega/export.py: the official key layout with its
config), which `pipeline cache-vggt --checkpoint` and `pipeline probe --checkpoint` load strictly; a rerun of
a finished run writes the same file again from its last checkpoint.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.vggt_omega.checkpoint import load_model_state, read_state_dict
from model.vggt_omega.embedded import init_weights_with_heads
from model.vggt_omega.export import save_vggt_omega
from model.vggt_omega.heads import VGGTOmegaWithHeads
from model.vggt_omega.losses import SceneTargets, geometry_loss, normalize_scene
from pipeline.loader import WindowSampler
from train.checkpoint import (
    ENCODER_META_KEYS,
    Checkpointer,
    CheckpointError,
    RunLock,
    RunLockError,
    load_training_state,
    read_meta,
)
from train.data import DataError
from train.distributed import DistInfo, all_reduce, barrier, init_distributed, parallelize, unwrap
from train.encoder_data import GeometryFrames, make_loader
from train.encoder_recipes import EncoderModelConfig, EncoderOptimConfig, EncoderTrainConfig
from train.metrics import MetricsLogger
from train.optim import clip_grad_norm, lr_factor
from train.overrides import to_dict
from train.trainer import NonFiniteLossError, StopFlag

EXPORT_NAME = "encoder.safetensors"
CONTENT_SECTIONS = ("model", "data", "loss")  # a resume must match these sections of the saved config


def build_model(cfg: EncoderModelConfig) -> VGGTOmegaWithHeads:
    """VGGT-Omega with heads at the configured size, the embedded init from `init_seed`, trainable."""
    model = VGGTOmegaWithHeads(cfg.vggt_config())
    init_weights_with_heads(model, cfg.init_seed)
    return model


def build_optimizer(model: nn.Module, cfg: EncoderOptimConfig) -> torch.optim.AdamW:
    """AdamW over two groups: matrices with weight decay, everything else (biases, norms, tokens) without."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            (decay if param.dim() >= 2 and not name.endswith("_token") else no_decay).append(param)
    groups = [
        {"params": decay, "weight_decay": cfg.weight_decay, "name": "decay"},
        {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"},
    ]
    return torch.optim.AdamW(
        groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, foreach=True
    )  # DDP: plain tensors


def resolve_resume(cfg: EncoderTrainConfig, ckpt: Checkpointer) -> Path | None:
    if cfg.checkpoint.resume == "none":
        return None
    if cfg.checkpoint.resume == "auto":
        return ckpt.latest()
    path = Path(cfg.checkpoint.resume)
    if (path / "latest").exists():  # a checkpoints/ dir was given
        return Checkpointer(path).latest()
    read_meta(path, ENCODER_META_KEYS)  # raises for a non-checkpoint dir
    return path


def config_diffs(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """`section.field: checkpoint X, config Y` for every content field that differs."""
    diffs = []
    for section in CONTENT_SECTIONS:
        old, new = saved.get(section, {}), current[section]
        for key in sorted(set(old) | set(new)):
            if json.dumps(old.get(key)) != json.dumps(new.get(key)):
                diffs.append(f"{section}.{key}: checkpoint {old.get(key)!r}, config {new.get(key)!r}")
    return diffs


def run(cfg: EncoderTrainConfig) -> dict[str, Any]:
    """Train `cfg` (resuming per cfg.checkpoint.resume); returns a summary (rank-local). Rank 0 holds the
    exclusive lock on cfg.out_dir for the whole run; a second writer is refused on every rank."""
    info = init_distributed(cfg.device)
    lock, error = None, None
    if info.is_main:
        try:
            lock = RunLock(Path(cfg.out_dir))
        except RunLockError as e:
            error = e
    failed = error is not None
    if info.world_size > 1:
        failed = bool(all_reduce([float(failed)], "max", info.device)[0])
    if failed:
        raise error or RunLockError(
            f"{cfg.out_dir}: rank 0 could not lock the run directory (see its message)"
        )
    try:
        return _run(cfg, info)
    finally:
        if lock is not None:
            lock.release()


def _run(cfg: EncoderTrainConfig, info: DistInfo) -> dict[str, Any]:
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    out_dir = Path(cfg.out_dir)
    ckpt = Checkpointer(out_dir / "checkpoints", cfg.checkpoint.keep_last, cfg.checkpoint.async_save)
    resume_path = resolve_resume(cfg, ckpt)
    config_dict = to_dict(cfg)
    if resume_path is not None:
        diffs = config_diffs(read_meta(resume_path, ENCODER_META_KEYS)["config"], config_dict)
        if diffs:
            raise CheckpointError(f"{resume_path} was written with another config: " + "; ".join(diffs))
    frames = GeometryFrames(cfg.data)
    sampler = WindowSampler(len(frames), cfg.data.seed, info.rank, info.world_size, drop_last=True)
    if len(sampler) < cfg.data.batch_size:
        raise DataError(f"{len(sampler)} samples per rank per epoch < data.batch_size={cfg.data.batch_size}")

    torch.manual_seed(cfg.seed)
    module = build_model(cfg.model)
    notes = [f"data: {json.dumps(frames.describe())}; {len(frames)} samples ({frames.orders} view orders)"]
    if cfg.checkpoint.init_from and resume_path is None:
        try:
            load_model_state(module, read_state_dict(cfg.checkpoint.init_from), cfg.checkpoint.init_from)
        except (OSError, ValueError, TypeError) as e:
            raise CheckpointError(f"checkpoint.init_from: {e}") from None
        notes.append(f"weights from {cfg.checkpoint.init_from}")
    model = parallelize(module, cfg.parallel, info)
    optimizer = build_optimizer(model, cfg.optim)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, cfg.optim.warmup_steps, cfg.steps, cfg.optim.min_lr_ratio)
    )
    torch.manual_seed(cfg.seed + info.rank)
    step, nonfinite_run, skipped = 0, 0, 0
    if resume_path is not None:
        meta = load_training_state(resume_path, model, optimizer, ENCODER_META_KEYS)
        scheduler.load_state_dict(meta["scheduler"])
        try:
            sampler.load_state_dict(meta["sampler"])
        except ValueError as e:
            raise CheckpointError(f"{resume_path}: data order does not fit these datasets ({e})") from e
        step, skipped, nonfinite_run = meta["step"], meta["skipped_steps"], meta["nonfinite_run"]
        notes.append(f"resumed from {resume_path} (rng {'restored' if meta['rng_restored'] else 'reseeded'})")
        if not meta["rng_restored"]:
            torch.manual_seed(cfg.seed + info.rank + 1_000_003 * step)

    logger = MetricsLogger(
        out_dir, info.is_main, cfg.steps, step, cfg.log.tensorboard, cfg.log.wandb, cfg.log.progress, cfg.name
    )
    for note in notes:
        logger.event(step, "info", note)
    state = {"step": step, "skipped": skipped, "nonfinite_run": nonfinite_run}
    try:
        with StopFlag() as stop:
            stopped = _loop(
                cfg, info, frames, sampler, model, optimizer, scheduler, ckpt, logger, stop, state
            )
        if state["step"] == cfg.steps:
            export = out_dir / EXPORT_NAME
            if info.is_main:
                save_vggt_omega(unwrap(model), export, export_note(cfg, frames))
                logger.event(state["step"], "export", f"{export} (official VGGT-Omega key layout)")
            barrier()
    finally:
        ckpt.wait()
        logger.close()
    return {**state, "stopped": stopped, "notes": notes, "out_dir": str(out_dir), "model": unwrap(model)}


def export_note(cfg: EncoderTrainConfig, frames: GeometryFrames) -> str:
    """What the exported weights are (the checkpoint's `note`; cache descriptors and reports repeat it)."""
    m = cfg.model
    data = ", ".join(f"{Path(d['root']).name} ({d['episodes']} episodes)" for d in frames.describe())
    return (
        f"VGGT-Omega aggregator + camera/dense heads at a reduced size (width {m.embed_dim}, {m.depth} layers), "
        f"geometry-trained by train/pretrain_encoder.py (recipe {cfg.name}, {cfg.steps} steps, init seed "
        f"{m.init_seed}) on simulator depth and cameras of {data} at {cfg.data.resolution} px; not the official "
        "VGGT-Omega weights"
    )


def _loop(
    cfg: EncoderTrainConfig,
    info: DistInfo,
    frames: GeometryFrames,
    sampler: WindowSampler,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ckpt: Checkpointer,
    logger: MetricsLogger,
    stop: StopFlag,
    state: dict[str, int],
) -> str:
    """Steps until cfg.steps (or a stop); `state` (step, skipped, nonfinite_run) is updated in place. Returns
    why it stopped: done, max_steps_per_run, signal or launcher_gone."""
    batch_size = cfg.data.batch_size
    samples_per_step = batch_size * info.world_size

    def loader_iter():
        if len(sampler) < batch_size:
            sampler.set_epoch(sampler.epoch + 1)
        return iter(make_loader(frames, sampler, cfg.data))

    def save(reason: str) -> None:
        meta = {
            "config": to_dict(cfg),
            "scheduler": scheduler.state_dict(),
            "sampler": sampler.state_dict(),
            "skipped_steps": state["skipped"],
            "nonfinite_run": state["nonfinite_run"],
            "world_size": info.world_size,
            "reason": reason,
            "data": frames.describe(),
        }
        path = ckpt.save(state["step"], model, optimizer, meta)
        logger.event(state["step"], "checkpoint", f"{reason}: {path}")

    it = loader_iter() if state["step"] < cfg.steps else iter(())
    run_steps, stop_reason = 0, "done"
    while state["step"] < cfg.steps:
        t_step = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            sampler.set_epoch(sampler.epoch + 1)
            it = loader_iter()
            batch = next(it)
        data_wait = time.perf_counter() - t_step
        sampler.advance(batch_size)
        images = batch["images"].to(info.device)  # [B, S, 3, H, W]
        targets = _to(
            normalize_scene(batch["camera_to_world"], batch["depth"], batch["intrinsics"]), info.device
        )
        outputs = model(images)
        loss, terms = geometry_loss(outputs, targets, cfg.loss)
        loss.backward()
        grad_norm = float(clip_grad_norm(model, cfg.optim.grad_clip))
        metrics = {
            "loss": float(loss.detach()),
            **{k: float(v.detach()) for k, v in terms.items()},
            "abs_rel": _abs_rel(outputs, targets),
        }
        finite = all(torch.isfinite(torch.tensor(v)) for v in metrics.values()) and bool(
            torch.isfinite(torch.tensor(grad_norm))
        )
        bad_any, stop_any = all_reduce([float(not finite), float(stop.requested)], "max", info.device)
        if bad_any:
            optimizer.zero_grad(set_to_none=True)
            state["skipped"] += 1
            state["nonfinite_run"] += 1
            logger.event(
                state["step"], "skipped", f"non-finite loss/grad norm ({metrics}, grad_norm={grad_norm})"
            )
            if state["nonfinite_run"] >= cfg.max_nonfinite_steps:
                raise NonFiniteLossError(
                    f"{state['nonfinite_run']} consecutive steps with NaN/inf loss or gradient norm "
                    f"(max_nonfinite_steps={cfg.max_nonfinite_steps}); last at step {state['step']}"
                )
        else:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            state["nonfinite_run"] = 0
        scheduler.step()
        state["step"] += 1
        run_steps += 1
        logger.advance()
        names = sorted(metrics)
        means = [v / info.world_size for v in all_reduce([metrics[k] for k in names], "sum", info.device)]
        step = state["step"]
        if step % cfg.log.interval == 0 or step == cfg.steps:
            elapsed = time.perf_counter() - t_step
            record = {
                **dict(zip(names, means, strict=True)),
                "grad_norm": grad_norm,
                "skipped": float(bad_any),
                "lr": optimizer.param_groups[0]["lr"],
                "samples_per_s": samples_per_step / elapsed,
                "data_wait_s": data_wait,
                "step_time_s": elapsed,
                "epoch": sampler.epoch,
            }
            logger.log(step, record)
        if stop_any:
            stop_reason = "launcher_gone" if stop.orphaned else "signal"
        elif cfg.max_steps_per_run and run_steps >= cfg.max_steps_per_run and step < cfg.steps:
            stop_reason = "max_steps_per_run"
        if stop_reason != "done" or step % cfg.checkpoint.interval == 0 or step == cfg.steps:
            save(stop_reason if stop_reason != "done" else ("final" if step == cfg.steps else "interval"))
        if stop_reason != "done":
            logger.event(step, "stopped", f"{stop_reason}; resume with the same command")
            break
    if state["step"] == cfg.steps and run_steps == 0:  # a finished run: its weights come from the checkpoint
        logger.event(state["step"], "info", f"the run had finished ({cfg.steps} steps); exporting it again")
    return stop_reason


def _to(targets: SceneTargets, device: torch.device) -> SceneTargets:
    """The targets on the model's device (normalize_scene runs on the CPU batch)."""
    return SceneTargets(
        targets.pose_encoding.to(device), targets.depth.to(device), targets.valid.to(device), targets.scale
    )


@torch.no_grad()
def _abs_rel(outputs: dict[str, torch.Tensor], targets: SceneTargets) -> float:
    """Mean |D - D*| / D* over the batch's valid pixels (normalised depths: no scale alignment)."""
    pred, true = outputs["depth"][..., 0][targets.valid], targets.depth[targets.valid]
    return float(((pred - true).abs() / true).mean()) if true.numel() else float("nan")
