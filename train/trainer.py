"""The training loop: data -> forward/backward (grad accumulation) -> non-finite check -> clip -> AdamW ->
schedule -> metrics -> checkpoint. Reads top to bottom; every rank runs the same code.

Stops cleanly (checkpoint, then return) on SIGTERM/SIGUSR1 from any rank, after `max_steps_per_run`, or
at `steps`. A step whose loss or gradient norm is NaN/inf on any rank is skipped on all ranks (no
optimizer update); `max_nonfinite_steps` consecutive skips abort the run.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.configs import RETIRED_FIELDS
from train.checkpoint import (
    Checkpointer,
    CheckpointError,
    RunLock,
    RunLockError,
    load_training_state,
    read_meta,
    transfer_model_weights,
)
from train.data import DataError, TrainData, build_data, make_loader
from train.distributed import DistInfo, all_reduce, init_distributed, parallelize, unwrap
from train.metrics import MetricsLogger, peak_memory_mib
from train.optim import build_optimizer, build_scheduler, clip_grad_norm
from train.overrides import to_dict
from train.recipes import TrainConfig

ModelFactory = Callable[[Any, dict], nn.Module]  # (model config, dataset stats) -> single-device module


class NonFiniteLossError(RuntimeError):
    """Too many consecutive steps with a NaN/inf loss or gradient norm."""


def gwm_vla_factory(model_cfg, stats: dict) -> nn.Module:
    from model.gwm_vla import GWMVLA  # imported here: the heavy transformers import only when used

    return GWMVLA(model_cfg, stats)


class StopFlag:
    """Set by SIGTERM/SIGUSR1 (preemption), or by the launcher's death: a torchrun worker whose parent (the
    agent) is gone was orphaned by a kill -9 of the launcher and must not keep training. The loop checks it once
    per step on every rank."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}
        self._parent = os.getppid() if "TORCHELASTIC_RUN_ID" in os.environ else None  # set by torchrun

    @property
    def orphaned(self) -> bool:
        return self._parent is not None and os.getppid() != self._parent

    @property
    def requested(self) -> bool:
        return self.signal is not None or self.orphaned

    def __enter__(self) -> StopFlag:  # noqa: PYI034
        for sig in (signal.SIGTERM, signal.SIGUSR1):
            with contextlib.suppress(ValueError):  # not the main thread: no handlers
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.signal = signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def model_config_diff(saved: dict, current: dict, prefix: str = "model") -> list[str]:
    """Fields whose checkpoint and config values differ (fields this version retired are not compared)."""
    diffs = []
    retired = RETIRED_FIELDS["GWMVLAConfig"] if prefix == "model" else frozenset()
    for key in sorted((set(saved) | set(current)) - retired):
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += model_config_diff(a, b, f"{prefix}.{key}")
        elif (list(a) if isinstance(a, (list, tuple)) else a) != (
            list(b) if isinstance(b, (list, tuple)) else b
        ):
            diffs.append(f"{prefix}.{key}: checkpoint {a!r}, config {b!r}")
    return diffs


def resolve_resume(cfg: TrainConfig, ckpt: Checkpointer) -> Path | None:
    if cfg.checkpoint.resume == "none":
        return None
    if cfg.checkpoint.resume == "auto":
        return ckpt.latest()
    path = Path(cfg.checkpoint.resume)
    if (path / "latest").exists():  # a checkpoints/ dir was given
        return Checkpointer(path).latest()
    read_meta(path)  # raises for a non-checkpoint dir
    return path


def set_determinism(cfg: TrainConfig) -> None:
    if cfg.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)


def micro_sync(model: nn.Module, last: bool):
    """Gradient sync only on the last micro-batch (DDP no_sync / FSDP2 set_requires_gradient_sync)."""
    if isinstance(model, nn.parallel.DistributedDataParallel):
        return contextlib.nullcontext() if last else model.no_sync()
    if hasattr(model, "set_requires_gradient_sync"):
        model.set_requires_gradient_sync(last)
    return contextlib.nullcontext()


def run(
    cfg: TrainConfig, model_factory: ModelFactory | None = None, caches: list | None = None
) -> dict[str, Any]:
    """Train `cfg` (resuming per cfg.checkpoint.resume); returns a summary dict (rank-local). Rank 0 holds an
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
        return _run(cfg, info, model_factory, caches)
    finally:
        if lock is not None:
            lock.release()


def _run(
    cfg: TrainConfig, info: DistInfo, model_factory: ModelFactory | None, caches: list | None
) -> dict[str, Any]:
    set_determinism(cfg)
    factory = model_factory or gwm_vla_factory
    out_dir = Path(cfg.out_dir)
    ckpt = Checkpointer(out_dir / "checkpoints", cfg.checkpoint.keep_last, cfg.checkpoint.async_save)
    resume_path = resolve_resume(cfg, ckpt)
    data: TrainData = build_data(
        cfg.data, cfg.model, info.rank, info.world_size, caches, fit=cfg.sizes_from_data
    )
    cfg = dataclasses.replace(cfg, model=data.model_cfg)  # sizes from the data: what checkpoints record
    config_dict = to_dict(cfg)
    if resume_path is not None:
        diffs = model_config_diff(read_meta(resume_path)["config"]["model"], config_dict["model"])
        if diffs:
            raise CheckpointError(f"{resume_path} was written with another model config: " + "; ".join(diffs))

    model_cfg = copy.deepcopy(cfg.model)
    notes = list(data.notes)
    if not data.has_cache and model_cfg.wm_loss_weight > 0:
        notes.append(
            f"world-model loss OFF: no VGGT cache attached (model.wm_loss_weight={model_cfg.wm_loss_weight} "
            "not used; the world model is frozen)"
        )
        model_cfg.wm_loss_weight = 0.0

    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    module = factory(model_cfg, data.stats)
    if (not data.has_cache or model_cfg.wm_loss_weight == 0) and hasattr(module, "world_model"):
        # lambda = 0 (or no cache): L_wm never reaches the world model, so it is frozen (DDP would otherwise
        # wait for gradients of parameters that get none); with a cache, L_wm is still reported
        module.world_model.requires_grad_(False)
        if data.has_cache:
            notes.append("model.wm_loss_weight=0: world model frozen, L_wm reported only (no gradient)")
    if cfg.checkpoint.init_from and resume_path is None:
        notes.extend(transfer_model_weights(Path(cfg.checkpoint.init_from), module))
    model = parallelize(module, cfg.parallel, info)
    optimizer = build_optimizer(model, cfg.optim)
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.steps)
    torch.manual_seed(cfg.seed + 1 + info.rank)  # per-rank noise stream (flow-matching noise, gamma)

    step, nonfinite_run, skipped = 0, 0, 0
    if resume_path is not None:
        meta = load_training_state(resume_path, model, optimizer)
        scheduler.load_state_dict(meta["scheduler"])
        try:
            data.sampler.load_state_dict(meta["sampler"])
        except ValueError as e:
            raise CheckpointError(f"{resume_path}: data order does not fit this dataset ({e})") from e
        step, skipped, nonfinite_run = meta["step"], meta["skipped_steps"], meta["nonfinite_run"]
        if not meta["rng_restored"]:
            torch.manual_seed(cfg.seed + 1 + info.rank + 1_000_003 * step)
        notes.append(
            f"resumed from {resume_path} (saved by {meta['world_size']} ranks, now {info.world_size}; "
            f"rng {'restored' if meta['rng_restored'] else 'reseeded'})"
        )

    logger = MetricsLogger(
        out_dir, info.is_main, cfg.steps, step, cfg.log.tensorboard, cfg.log.wandb, cfg.log.progress, cfg.name
    )
    for note in notes:
        logger.event(step, "info", note)
    try:
        with StopFlag() as stop:
            result = _loop(
                cfg,
                info,
                data,
                model,
                optimizer,
                scheduler,
                ckpt,
                logger,
                stop,
                config_dict,
                step,
                skipped,
                nonfinite_run,
            )
    finally:
        ckpt.wait()
        logger.close()
    return {**result, "notes": notes, "wm_loss": data.has_cache, "out_dir": str(out_dir)}


def _loop(
    cfg,
    info: DistInfo,
    data: TrainData,
    model,
    optimizer,
    scheduler,
    ckpt: Checkpointer,
    logger: MetricsLogger,
    stop: StopFlag,
    config_dict,
    step: int,
    skipped: int,
    nonfinite_run: int,
):
    sampler, accum, batch = data.sampler, cfg.optim.grad_accum, cfg.data.batch_size
    samples_per_step = batch * accum * info.world_size

    def loader_iter():
        if len(sampler) < batch:
            sampler.set_epoch(sampler.epoch + 1)
            if len(sampler) < batch:
                raise DataError(f"{len(sampler)} windows per rank per epoch < data.batch_size={batch}")
        # the loader's base seed comes from its own generator, not the global RNG (which drives the noise)
        return iter(make_loader(data, cfg.data, torch.Generator().manual_seed(cfg.data.seed + sampler.epoch)))

    def save(reason: str) -> None:
        meta = {
            "config": config_dict,
            "scheduler": scheduler.state_dict(),
            "sampler": sampler.state_dict(),
            "skipped_steps": skipped,
            "nonfinite_run": nonfinite_run,
            "world_size": info.world_size,
            "reason": reason,
            "stats": data.stats,
            "dataset": data.spec,
        }
        path = ckpt.save(step, model, optimizer, meta)
        logger.event(step, "checkpoint", f"{reason}: {path}")

    it = loader_iter()
    start_step, run_steps, stop_reason = step, 0, "done"
    while step < cfg.steps:
        t_step = time.perf_counter()
        data_wait, metric_sums = 0.0, {}
        phase = dict.fromkeys(("forward_s", "backward_s", "optimizer_s", "sync_s"), 0.0)  # log.phase_times
        for micro in range(accum):
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                sampler.set_epoch(sampler.epoch + 1)
                it = loader_iter()
                item = next(it)
            data_wait += time.perf_counter() - t0
            sampler.advance(batch)
            with micro_sync(model, micro == accum - 1):
                t1 = time.perf_counter()
                loss, metrics = model(item)
                t2 = time.perf_counter()
                (loss / accum).backward()  # DDP: the bucketed gradient all-reduce overlaps this
                phase["forward_s"] += t2 - t1
                phase["backward_s"] += time.perf_counter() - t2
            for key, value in metrics.items():
                metric_sums[key] = metric_sums.get(key, 0.0) + float(value) / accum
        t3 = time.perf_counter()
        grad_norm = float(clip_grad_norm(model, cfg.optim.grad_clip))
        finite = all(torch.isfinite(torch.tensor(v)) for v in metric_sums.values()) and torch.isfinite(
            torch.tensor(grad_norm)
        )
        phase["optimizer_s"] += time.perf_counter() - t3  # gradient clipping (its norm is reduced)
        t4 = time.perf_counter()
        wait_max, bad_any, stop_any = all_reduce(
            [data_wait, float(not finite), float(stop.requested)], "max", info.device
        )
        phase["sync_s"] += time.perf_counter() - t4
        lrs = {g["name"]: g["lr"] for g in optimizer.param_groups}
        if bad_any:
            optimizer.zero_grad(set_to_none=True)
            skipped, nonfinite_run = skipped + 1, nonfinite_run + 1
            logger.event(
                step,
                "skipped",
                f"non-finite loss/grad norm (loss={metric_sums.get('loss')}, "
                f"grad_norm={grad_norm}); {nonfinite_run} in a row",
            )
            if nonfinite_run >= cfg.max_nonfinite_steps:
                raise NonFiniteLossError(
                    f"{nonfinite_run} consecutive steps with NaN/inf loss or gradient norm "
                    f"(max_nonfinite_steps={cfg.max_nonfinite_steps}); last at step {step}"
                )
        else:
            t5 = time.perf_counter()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            phase["optimizer_s"] += time.perf_counter() - t5
            nonfinite_run = 0
        t6 = time.perf_counter()
        scheduler.step()
        phase["optimizer_s"] += time.perf_counter() - t6
        step, run_steps = step + 1, run_steps + 1
        logger.advance()
        names = sorted(metric_sums)
        t7 = time.perf_counter()
        means = [v / info.world_size for v in all_reduce([metric_sums[k] for k in names], "sum", info.device)]
        phase["sync_s"] += time.perf_counter() - t7
        if step % cfg.log.interval == 0 or step == cfg.steps:
            elapsed = time.perf_counter() - t_step
            record = {
                **dict(zip(names, means, strict=True)),
                "grad_norm": grad_norm,
                "skipped": float(bad_any),
                "lr": lrs.get("action_head", next(iter(lrs.values()))),
                **{f"lr/{k}": v for k, v in lrs.items()},
                "samples_per_s": samples_per_step / elapsed,
                "data_wait_max_s": wait_max,
                "step_time_s": elapsed,
                "peak_memory_mib": peak_memory_mib(info.device),
                "epoch": sampler.epoch,
                **(phase if cfg.log.phase_times else {}),  # this rank's clock (rank 0 logs)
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
    return {
        "step": step,
        "start_step": start_step,
        "stopped": stop_reason,
        "skipped_steps": skipped,
        "model": unwrap(model),
    }
