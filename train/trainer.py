"""The training loop: `run` builds the run (data, model, optimizer, resume) and `Trainer` trains it. A step is
data -> forward/backward (grad accumulation) -> clip -> AdamW (skipped when the gradient norm is NaN/inf) ->
schedule, with no host sync: the host reads the steps' values only at sync points (log and checkpoint steps),
all ranks together in one collective. Every rank runs the same code.

Stops cleanly (checkpoint, then return) on SIGTERM/SIGUSR1 from any rank (at the next sync point), after
`max_steps_per_run`, or at `steps`. A step whose global gradient norm is NaN/inf (a non-finite loss makes it so)
leaves the weights untouched on every rank; `max_nonfinite_steps` consecutive skips abort the run, noticed at the
sync point that follows them (docs/training.md, "Non-finite steps").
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
from train.metrics import HOST_CLOCKS, MetricsLogger, StepWindow, data_wait_max, peak_memory_mib
from train.optim import build_optimizer, build_scheduler, clip_grad_norm, optimizer_step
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
    agent) is gone was orphaned by a kill -9 of the launcher and must not keep training. The trainer reads it at
    every sync point, every rank's flag in the one reduction there."""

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
            parts = RunParts(cfg, info, data, model, optimizer, scheduler, ckpt, logger, stop, config_dict)
            result = Trainer(parts, LoopState(step, skipped, nonfinite_run)).fit()
    finally:
        ckpt.wait()
        logger.close()
    return {**result, "notes": notes, "wm_loss": data.has_cache, "out_dir": str(out_dir)}


@dataclasses.dataclass(frozen=True)
class RunParts:
    """What `_run` builds once per run and the trainer uses: config, process, data, the wrapped model and its
    optimizer and schedule, checkpointer, logger, stop flag, and the config as checkpoints record it."""

    cfg: TrainConfig
    info: DistInfo
    data: TrainData
    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any
    ckpt: Checkpointer
    logger: MetricsLogger
    stop: StopFlag
    config_dict: dict[str, Any]


@dataclasses.dataclass
class LoopState:
    """The loop's counters a checkpoint records: optimizer steps done, steps skipped, current non-finite run."""

    step: int = 0
    skipped: int = 0
    nonfinite_run: int = 0


class Trainer:
    """One run's training state; `train_step` is one optimizer step and `fit` the loop.

    `train_step` never reads a value from the device: the metrics, the gradient norm and the skip decision stay
    tensors in a `StepWindow`, and a step whose global gradient norm is NaN/inf is skipped by the optimizer
    kernel itself (`optimizer_step`). The host learns of them at the next *sync point* — a log step
    (`log.interval`), a checkpoint step, the last step of the run or of `max_steps_per_run` — where `sync`
    reduces the window over ranks in one collective: it logs the skipped steps and the record, aborts after
    `max_nonfinite_steps` skips in a row, and saves and stops when any rank asked to stop.
    """

    def __init__(self, parts: RunParts, state: LoopState) -> None:
        self.parts, self.state = parts, state
        cfg, info = parts.cfg, parts.info
        self.accum, self.batch = cfg.optim.grad_accum, cfg.data.batch_size
        self.samples_per_step = self.batch * self.accum * info.world_size
        self.window = StepWindow()
        self.pending: list[dict[str, Any]] = []  # reduced steps since the last record
        self.sync_s = 0.0  # time spent in reductions since the last record
        self.run_steps = 0  # steps of this invocation
        self.lrs: dict[str, float] = {}  # learning rate per group of the last step
        self.iterator = self._loader_iter()

    def _loader_iter(self):
        sampler, batch = self.parts.data.sampler, self.batch
        if len(sampler) < batch:
            sampler.set_epoch(sampler.epoch + 1)
            if len(sampler) < batch:
                raise DataError(f"{len(sampler)} windows per rank per epoch < data.batch_size={batch}")
        # the loader's base seed comes from its own generator, not the global RNG (which drives the noise)
        generator = torch.Generator().manual_seed(self.parts.cfg.data.seed + sampler.epoch)
        return iter(make_loader(self.parts.data, self.parts.cfg.data, generator))

    def _next_batch(self) -> Any:
        try:
            item = next(self.iterator)
        except StopIteration:
            self.parts.data.sampler.set_epoch(self.parts.data.sampler.epoch + 1)
            self.iterator = self._loader_iter()
            item = next(self.iterator)
        self.parts.data.sampler.advance(self.batch)
        return item

    def train_step(self) -> None:
        """grad_accum micro-batches -> clip -> AdamW (skipped on the device when the norm is not finite) ->
        schedule; the step's values go to the window. No host sync, no collective of the trainer's own."""
        p = self.parts
        clocks = dict.fromkeys(HOST_CLOCKS, 0.0)
        t_step = time.perf_counter()
        metrics: dict[str, torch.Tensor] = {}
        for micro in range(self.accum):
            t0 = time.perf_counter()
            item = self._next_batch()
            t1 = time.perf_counter()
            with micro_sync(p.model, micro == self.accum - 1):
                loss, values = p.model(item)
                t2 = time.perf_counter()
                (loss / self.accum).backward()  # DDP: the bucketed gradient all-reduce overlaps this
            t3 = time.perf_counter()
            for key, value in values.items():
                metrics[key] = metrics.get(key, 0.0) + value.detach().double() / self.accum
            clocks["data_wait_s"] += t1 - t0
            clocks["forward_s"] += t2 - t1
            clocks["backward_s"] += t3 - t2
        t4 = time.perf_counter()
        grad_norm = clip_grad_norm(p.model, p.cfg.optim.grad_clip)  # global over ranks: every rank agrees
        skipped = (~torch.isfinite(grad_norm)).float()  # 0-d, 1.0 = no update
        self.lrs = {g["name"]: g["lr"] for g in p.optimizer.param_groups}
        optimizer_step(p.optimizer, skipped)
        p.optimizer.zero_grad(set_to_none=True)
        p.scheduler.step()
        clocks["optimizer_s"] = time.perf_counter() - t4
        clocks["step_s"] = time.perf_counter() - t_step
        self.window.add(metrics, grad_norm, skipped, clocks)
        self.state.step += 1
        self.run_steps += 1
        p.logger.advance()

    def at_sync_point(self) -> bool:
        cfg, step = self.parts.cfg, self.state.step
        return (
            step % cfg.log.interval == 0
            or step % cfg.checkpoint.interval == 0
            or step == cfg.steps
            or bool(cfg.max_steps_per_run and self.run_steps >= cfg.max_steps_per_run)
        )

    def sync(self) -> str | None:
        """Reduce the window over ranks; log skipped steps (abort after max_nonfinite_steps in a row) and, at a
        log step, the record; checkpoint when due. Returns why the run stops here, or None."""
        p, state = self.parts, self.state
        t0 = time.perf_counter()
        steps, stop_any = self.window.reduce(p.stop.requested, p.info.device)
        self.sync_s += time.perf_counter() - t0
        first = state.step - len(steps)  # the 0-based index of the window's first step
        for index, values in enumerate(steps, first):
            self._count_skip(index, values)
        self.pending += steps
        if state.step % p.cfg.log.interval == 0 or state.step == p.cfg.steps:
            self._log()
        reason = None
        if stop_any:
            reason = "launcher_gone" if p.stop.orphaned else "signal"
        elif (
            p.cfg.max_steps_per_run and self.run_steps >= p.cfg.max_steps_per_run and state.step < p.cfg.steps
        ):
            reason = "max_steps_per_run"
        if reason or state.step % p.cfg.checkpoint.interval == 0 or state.step == p.cfg.steps:
            self.save(reason or ("final" if state.step == p.cfg.steps else "interval"))
        if reason:
            p.logger.event(state.step, "stopped", f"{reason}; resume with the same command")
        return reason

    def _count_skip(self, index: int, values: dict[str, Any]) -> None:
        state = self.state
        if not values["skipped"]:
            state.nonfinite_run = 0
            return
        state.skipped, state.nonfinite_run = state.skipped + 1, state.nonfinite_run + 1
        self.parts.logger.event(
            index,
            "skipped",
            f"non-finite gradient norm (loss={values.get('loss')}, grad_norm={values['grad_norm']}); "
            f"{state.nonfinite_run} in a row",
        )
        if state.nonfinite_run >= self.parts.cfg.max_nonfinite_steps:
            raise NonFiniteLossError(
                f"{state.nonfinite_run} consecutive steps with NaN/inf loss or gradient norm "
                f"(max_nonfinite_steps={self.parts.cfg.max_nonfinite_steps}); last at step {index}"
            )

    def _log(self) -> None:
        """The record of a log step: its own losses, gradient norm and learning rates; over the steps since the
        last record, the throughput, the time split, the data wait (max over ranks) and the skipped steps."""
        p, steps = self.parts, self.pending
        n = len(steps)
        elapsed = sum(s["step_s"] for s in steps) + self.sync_s
        last, names = steps[-1], self.window.names or []
        lrs = self.lrs
        record = {
            **{k: last[k] for k in names},
            "grad_norm": last["grad_norm"],
            "skipped": sum(int(s["skipped"]) for s in steps),
            "lr": lrs.get("action_head", next(iter(lrs.values()))),
            **{f"lr/{k}": v for k, v in lrs.items()},
            "samples_per_s": self.samples_per_step * n / elapsed,
            "data_wait_max_s": data_wait_max(steps),
            "step_time_s": elapsed / n,
            "peak_memory_mib": peak_memory_mib(p.info.device),
            "epoch": p.data.sampler.epoch,
        }
        if p.cfg.log.phase_times:  # this rank's clock (rank 0 logs), per step
            for key in ("forward_s", "backward_s", "optimizer_s"):
                record[key] = sum(s[key] for s in steps) / n
            record["sync_s"] = self.sync_s / n
        p.logger.log(self.state.step, record)
        self.pending, self.sync_s = [], 0.0

    def save(self, reason: str) -> None:
        p, state = self.parts, self.state
        meta = {
            "config": p.config_dict,
            "scheduler": p.scheduler.state_dict(),
            "sampler": p.data.sampler.state_dict(),
            "skipped_steps": state.skipped,
            "nonfinite_run": state.nonfinite_run,
            "world_size": p.info.world_size,
            "reason": reason,
            "stats": p.data.stats,
            "dataset": p.data.spec,
        }
        path = p.ckpt.save(state.step, p.model, p.optimizer, meta)
        p.logger.event(state.step, "checkpoint", f"{reason}: {path}")

    def fit(self) -> dict[str, Any]:
        """Train up to cfg.steps (or until stopped); returns the run's summary."""
        start_step, stopped = self.state.step, None
        while self.state.step < self.parts.cfg.steps and stopped is None:
            self.train_step()
            if self.at_sync_point():
                stopped = self.sync()
        return {
            "step": self.state.step,
            "start_step": start_step,
            "stopped": stopped or "done",
            "skipped_steps": self.state.skipped,
            "model": unwrap(self.parts.model),
        }
