"""This process's share of a multi-process job, read from the launcher's environment: torchrun's RANK /
WORLD_SIZE, else srun's SLURM_PROCID / SLURM_NTASKS (the static executor of `pipeline ingest` and
`pipeline cache-vggt`: rank i takes the tasks i % WORLD_SIZE)."""

from __future__ import annotations

import os

LAUNCHER_VARIABLES = (("RANK", "WORLD_SIZE"), ("SLURM_PROCID", "SLURM_NTASKS"))  # first pair set wins


def distributed_rank() -> tuple[int, int]:
    """(rank, world size) of this process; (0, 1) when no launcher set them. A rank outside [0, world)
    raises ValueError naming both variables."""
    for r, w in LAUNCHER_VARIABLES:
        if r in os.environ and w in os.environ:
            rank, world = int(os.environ[r]), int(os.environ[w])
            if not 0 <= rank < world:
                raise ValueError(f"bad {r}={rank} for {w}={world}")
            return rank, world
    return 0, 1
