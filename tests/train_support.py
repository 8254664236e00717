"""Shared pieces of the train/ tests (no tests here): a small stand-in model with the GWM-VLA contract
`forward(batch) -> (loss, metrics)`, a synthetic VGGT cache implementing pipeline.loader.WindowCache, a
tiny ingested LIBERO dataset, and the torchrun worker (`python tests/train_support.py SPEC.json`)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn


class Block(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1, self.fc2 = nn.Linear(width, 2 * width), nn.Linear(2 * width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(torch.nn.functional.gelu(self.fc1(self.norm(x))))  # [B, N, w]


class Tower(nn.Module):
    def __init__(self, width: int, depth: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([Block(width) for _ in range(depth)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        return x


class WorldModel(Tower):
    def __init__(self, token_dim: int, width: int) -> None:
        super().__init__(width, 1)
        self.inp, self.out = nn.Linear(token_dim, width), nn.Linear(width, token_dim)


class StandIn(nn.Module):
    """Loss from images + state + noisy actions (global-RNG noise, like flow matching) and, with a cache,
    an L1 world-model loss on the wm.* tokens. `nan_calls`: training forward calls that return NaN."""

    def __init__(
        self,
        cfg,
        stats: dict,
        width: int = 16,
        nan_calls: tuple[int, ...] = (),
        record: str | None = None,
        sleep: float = 0.0,
    ):
        super().__init__()
        self.cfg, self.width = cfg, width
        Da, Ds, D = cfg.action_dim, cfg.state_dim, cfg.world_model.token_dim
        self.vlm = nn.Linear(3 + Ds, width)
        self.vlm_tower = Tower(width, 2)
        self.action_head = Tower(width, 2)
        self.action_in, self.action_out = nn.Linear(Da, width), nn.Linear(width, Da)
        self.world_model = WorldModel(D, width)
        self.register_buffer("action_mean", torch.tensor(stats["action"]["mean"], dtype=torch.float32))
        self.register_buffer(
            "action_std", torch.tensor(stats["action"]["std"], dtype=torch.float32).clamp(min=1e-6)
        )
        self.nan_calls, self.calls, self.record, self.sleep = set(nan_calls), 0, record, sleep

    def forward(self, batch):
        if self.sleep:
            time.sleep(self.sleep)
        if self.record:
            rank = int(os.environ.get("RANK", "0"))
            with open(f"{self.record}.rank{rank}", "a") as f:
                pairs = zip(batch["episode_index"].tolist(), batch["frame_index"].tolist(), strict=True)
                f.write(json.dumps([list(p) for p in pairs]) + "\n")
        views = sorted(k for k in batch if k.startswith("observation.images."))
        img = torch.stack([batch[v].float().mean((1, 2)) / 255 for v in views], 0).mean(0)  # [B, 3]
        ctx = self.vlm_tower(self.vlm(torch.cat([img, batch["observation.state"]], -1))[:, None])  # [B, 1, w]
        action = (batch["action"] - self.action_mean) / self.action_std  # [B, T, Da]
        noise = torch.randn_like(action)  # [B, T, Da]
        h = self.action_head(self.action_in(0.5 * (action + noise)) + ctx)  # [B, T, w]
        valid = (~batch["action_is_pad"]).float()[..., None]  # [B, T, 1]
        loss_action = (((self.action_out(h) - (action - noise)) ** 2) * valid).sum() / valid.sum().clamp(
            min=1
        )
        loss, metrics = loss_action, {"loss_action": loss_action.detach()}
        if "wm.patch_tokens" in batch:
            patches = batch["wm.patch_tokens"].float()  # [B, T+1, P, D]
            wm = self.world_model
            pred = wm.out(wm(wm.inp(patches[:, :-1].flatten(1, 2)) + ctx))  # [B, T*P, D]
            loss_wm = (pred - patches[:, 1:].flatten(1, 2)).abs().mean()
            loss = loss + self.cfg.wm_loss_weight * loss_wm
            metrics["loss_wm"] = loss_wm.detach()
        if self.training:
            self.calls += 1
            if self.calls in self.nan_calls:
                loss = loss * float("nan")
        metrics["loss"] = loss.detach()
        return loss, metrics


class SyntheticCache:
    """pipeline.loader.TrainingCache over per-episode lengths: deterministic tokens of (episode, frame)."""

    def __init__(self, lengths, num_patches: int, dim: int, layer: int = 23):
        self._lengths = np.asarray(lengths)
        self.episode_lengths = self._lengths
        self.descriptor: dict = {}  # pipeline.loader.TrainingCache: no cache.json
        self.num_patches, self.dim, self.layer = num_patches, dim, layer

    def tokens(self, ep: int, frame: int, n: int) -> np.ndarray:
        grid = np.arange(n * self.dim, dtype=np.float32).reshape(n, self.dim)
        return np.sin(0.01 * grid + 0.7 * ep + 0.3 * frame).astype(np.float16)  # [n, D]

    def read_window(self, episode_index: int, frame_index: int, horizon: int) -> dict[str, np.ndarray]:
        length = int(self._lengths[episode_index])
        if frame_index >= length:
            raise IndexError(f"frame {frame_index} past episode {episode_index} (length {length})")
        frames = [min(frame_index + k, length - 1) for k in range(horizon + 1)]
        return {
            "wm.patch_tokens": np.stack([self.tokens(episode_index, f, self.num_patches) for f in frames]),
            "wm.register_tokens": np.stack([self.tokens(episode_index, f, 17) for f in frames[:horizon]]),
            "wm.is_pad": np.array([frame_index + k >= length for k in range(horizon + 1)]),
        }


def make_dataset(root: Path, lengths=(9, 5, 7, 11)) -> Path:
    """Ingest a LIBERO-layout HDF5 fixture with `pipeline ingest libero` into root/ds."""
    from libero_fixtures import write_libero_file

    from pipeline.cli import main

    out = root / "ds"
    if not out.exists():
        write_libero_file(root / "src" / "a_demo.hdf5", num_demos=len(lengths), lengths=list(lengths))
        assert main(["ingest", "libero", str(root / "src"), "--out", str(out), "--no-progress"]) == 0
    return out


def standin_config(ds: Path, out: Path, *overrides: str):
    """The debug recipe pointed at `ds`, quiet, with `overrides` applied."""
    from train.overrides import apply_overrides
    from train.recipes import debug

    base = [
        f"--data.roots={ds}",
        f"--out_dir={out}",
        "--log.progress=false",
        "--log.tensorboard=false",
        "--data.batch_size=2",
        "--steps=6",
        "--checkpoint.interval=2",
        "--optim.warmup_steps=2",
    ]
    return apply_overrides(debug(), base + list(overrides))


def standin_factory(**kwargs):
    return lambda cfg, stats: StandIn(cfg, stats, **kwargs)


def worker(spec_path: str) -> None:
    """Runs the spec's list of {"overrides": [...], "record": path|None} one after another."""
    from train.trainer import run

    spec = json.loads(Path(spec_path).read_text())
    for item in spec["runs"]:
        cfg = standin_config(Path(spec["ds"]), Path(item["out"]), *item["overrides"])
        cache = None
        if item.get("cache"):
            from pipeline.dataset import ShardedDataset

            lengths = ShardedDataset(spec["ds"]).lengths
            cache = [
                SyntheticCache(lengths, cfg.model.world_model.num_patches, cfg.model.world_model.token_dim)
            ]
        # "real": the tiny GWM-VLA itself (the trainer's default factory), not the stand-in
        factory = (
            None
            if item.get("real")
            else standin_factory(record=item.get("record"), sleep=item.get("sleep", 0.0))
        )
        run(cfg, factory, cache)


if __name__ == "__main__":
    torch.set_num_threads(1)
    worker(sys.argv[1])
