"""Rank-0 metric sinks: <out_dir>/metrics.jsonl (always), TensorBoard (if installed), wandb offline (opt-in),
and a tqdm progress bar with ETA; and `StepWindow`, the per-step values the trainer keeps on the device
between its sync points and reduces over ranks there, in one collective and one device-to-host copy."""

from __future__ import annotations

import importlib.util
import json
import os
import resource
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

METRICS_FILE = "metrics.jsonl"


def peak_memory_mib(device: torch.device) -> float:
    """Peak allocated CUDA memory, or the process's peak resident set size on CPU, in MiB."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # ru_maxrss is KiB on Linux


# this rank's host clocks of one step (seconds), in StepWindow's column order; `step_s` is the whole step
HOST_CLOCKS = ("data_wait_s", "forward_s", "backward_s", "optimizer_s", "step_s")


class StepWindow:
    """The steps since the trainer's last sync point: per step the model's metrics (0-d device tensors, mean
    over the micro-batches), the global gradient norm and the skip flag (device tensors too), and this rank's
    host clocks (`HOST_CLOCKS`). Nothing is read from the device until `reduce`."""

    def __init__(self) -> None:
        self.names: list[str] | None = None  # metric keys, sorted (the same on every step and rank)
        self._device: list[torch.Tensor] = []  # per step: float64 [M + 2] (metrics, grad norm, skipped)
        self._host: list[list[float]] = []  # per step: HOST_CLOCKS

    def __len__(self) -> int:
        return len(self._device)

    def add(
        self,
        metrics: dict[str, torch.Tensor],
        grad_norm: torch.Tensor,
        skipped: torch.Tensor,
        clocks: dict[str, float],
    ) -> None:
        """Record one step (no host sync: the values are stacked on their device)."""
        names = sorted(metrics)
        if self.names is None:
            self.names = names
        elif names != self.names:
            raise ValueError(f"the model's metrics changed from {self.names} to {names} between steps")
        values = [metrics[k].detach().to(torch.float64) for k in names]
        self._device.append(torch.stack([*values, grad_norm.detach().double(), skipped.double()]))  # [M+2]
        self._host.append([float(clocks[k]) for k in HOST_CLOCKS])

    def reduce(self, stop: bool, device: torch.device) -> tuple[list[dict[str, Any]], bool]:
        """-> (one dict per step, whether any rank asked to stop), and the window is empty again.

        Per step: every metric as the mean over ranks, `grad_norm` and `skipped` (global, so equal on every rank),
        `data_wait_ranks` (the data wait of every rank, in rank order) and this rank's HOST_CLOCKS. One
        all_gather of a float64 [W, n, M + 2 + |HOST_CLOCKS| + 1] tensor, then one copy to the host."""
        if not self._device:
            return [], stop
        names = self.names or []
        host = torch.tensor([[*clocks, float(stop)] for clocks in self._host], dtype=torch.float64).to(
            device
        )  # [n, |HOST_CLOCKS| + 1]
        local = torch.cat([torch.stack(self._device), host], 1)  # [n, C]
        rank, ranks = 0, local[None]  # [1, n, C]
        if dist.is_available() and dist.is_initialized():
            parts = [torch.empty_like(local) for _ in range(dist.get_world_size())]
            dist.all_gather(parts, local)
            rank, ranks = dist.get_rank(), torch.stack(parts)  # [W, n, C]
        values = ranks.cpu().numpy()  # the one device-to-host copy
        mine = values[rank]  # [n, C]
        self._device, self._host = [], []
        m, wait = len(names), len(names) + 2
        steps = []
        for i in range(values.shape[1]):
            row: dict[str, Any] = {k: float(values[:, i, j].mean()) for j, k in enumerate(names)}
            row["grad_norm"], row["skipped"] = float(values[0, i, m]), float(values[0, i, m + 1])
            row["data_wait_ranks"] = [float(x) for x in values[:, i, wait]]
            row.update((k, float(mine[i, wait + j])) for j, k in enumerate(HOST_CLOCKS))
            steps.append(row)
        return steps, bool(np.any(values[:, :, -1] > 0))


def data_wait_max(steps: list[dict[str, Any]]) -> float:
    """The data wait per step of the rank that waited most, over `StepWindow.reduce` rows: each rank's mean over
    the steps, then the max over ranks (one starved rank holds every other one up at the next collective)."""
    return float(np.mean([s["data_wait_ranks"] for s in steps], axis=0).max())


def read_metrics(out_dir: str | Path) -> list[dict[str, Any]]:
    """Records of metrics.jsonl; a resumed run's records follow the interrupted run's up to its resume step."""
    path = Path(out_dir) / METRICS_FILE
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_metrics(path: Path, start_step: int) -> None:
    """Keep only the records of steps <= start_step (the step a run resumes from; 0 for a fresh run): the steps a
    killed run logged after its last checkpoint are run again, and a curve must not show them twice. A torn last
    line (kill -9 mid-write) goes too. Atomic (temporary file + rename)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if int(record.get("step", 0)) <= start_step:
            kept.append(line)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text("".join(f"{line}\n" for line in kept))
    os.replace(tmp, path)


class MetricsLogger:
    """Writes metric records on rank 0; a no-op on other ranks."""

    def __init__(
        self,
        out_dir: str | Path,
        enabled: bool,
        total_steps: int,
        start_step: int,
        tensorboard: bool = True,
        wandb: bool = False,
        progress: bool = True,
        run_name: str = "run",
    ):
        self.enabled = enabled
        self.out_dir = Path(out_dir)
        self._file = self._tb = self._wandb = self._bar = None
        self.backends = ["jsonl"]
        if not enabled:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        truncate_metrics(self.out_dir / METRICS_FILE, start_step)
        self._file = open(self.out_dir / METRICS_FILE, "a")  # noqa: SIM115 (closed in close())
        if tensorboard and importlib.util.find_spec("tensorboard") is not None:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: TensorBoard drops the killed run's events from this step on, like the JSONL
            self._tb = SummaryWriter(
                str(self.out_dir / "tensorboard"), purge_step=start_step + 1 if start_step else None
            )
            self.backends.append("tensorboard")
        if wandb and importlib.util.find_spec("wandb") is not None:
            import wandb as wb

            os.environ.setdefault("WANDB_MODE", "offline")
            self._wandb = wb.init(project="gwm-vla", name=run_name, dir=str(self.out_dir), resume="allow")
            self.backends.append("wandb")
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(
                total=total_steps, initial=start_step, desc=run_name, unit="step", dynamic_ncols=True
            )

    def event(self, step: int, kind: str, message: str) -> None:
        """A non-metric line (world-model loss off, skipped step, checkpoint, preemption)."""
        if not self.enabled:
            return
        line = f"[step {step}] {kind}: {message}"
        if self._bar is not None:
            self._bar.write(line)
        else:
            print(line, flush=True)
        self._file.write(json.dumps({"step": step, "event": kind, "message": message}) + "\n")
        self._file.flush()

    def log(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps({"step": step, **values}) + "\n")
        self._file.flush()
        if self._tb is not None:
            for key, value in values.items():
                self._tb.add_scalar(key, value, step)
        if self._wandb is not None:
            self._wandb.log(values, step=step)
        if self._bar is not None:
            self._bar.set_postfix({k: f"{values[k]:.4g}" for k in ("loss", "lr") if k in values})

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        if self._tb is not None:
            self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()
        if self._file is not None:
            self._file.close()
