"""A tiny training run for tests that need a real checkpoint (debug recipe, 2 steps, one checkpoint)."""

from __future__ import annotations

from pathlib import Path


def train_tiny(dataset: Path, run_dir: Path, *overrides: str) -> Path:
    """Train the debug recipe on `dataset` into `run_dir`; returns its checkpoints/ folder."""
    from train.overrides import apply_overrides
    from train.recipes import debug
    from train.trainer import run

    cfg = apply_overrides(
        debug(),
        [
            f"--data.roots={dataset}",
            f"--out_dir={run_dir}",
            "--steps=2",
            "--checkpoint.interval=2",
            "--data.batch_size=2",
            "--log.progress=false",
            "--log.tensorboard=false",
            *overrides,
        ],
    )
    run(cfg)
    return run_dir / "checkpoints"
