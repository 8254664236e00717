"""Encoder pretraining: `[torchrun --nproc_per_node=N] train/pretrain_encoder.py --config <recipe> [--a.b=value ...]`

Trains VGGT-Omega (aggregator + camera head + dense head; default: the embedded size) with VGGT's camera and
depth losses on the views, simulator depth and stored cameras of dataset shards, and writes
<out_dir>/encoder.safetensors in the official VGGT-Omega key layout (`pipeline cache-vggt --checkpoint` and
`pipeline probe --checkpoint` load it strictly). Rerunning the same command resumes it.
... --print-config    prints the resolved config as JSON and exits
"""

import sys
from pathlib import Path

if __name__ == "__main__":  # run as a script: import the package `train`, not this folder's modules
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    sys.path.insert(0, str(here.parent))

import json

from common.exitcodes import BAD_INPUT, BUSY, FAILED, OK
from train.cli import parse_command, usage
from train.encoder_recipes import ENCODER_RECIPES
from train.overrides import ConfigError, to_dict

DEFAULT_RECIPE = "encoder_debug"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        launch, cfg = parse_command(list(argv), ENCODER_RECIPES, DEFAULT_RECIPE)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    if launch.help:
        print(usage(__doc__ or "", ENCODER_RECIPES, DEFAULT_RECIPE, cfg))
        return OK
    if launch.print_config:
        print(json.dumps(to_dict(cfg), indent=1))
        return OK
    from train.checkpoint import CheckpointError, RunLockError
    from train.data import DataError
    from train.encoder_trainer import run
    from train.trainer import NonFiniteLossError

    try:
        result = run(cfg)
    except (DataError, CheckpointError) as e:  # the data or checkpoint given is wrong
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return BAD_INPUT
    except RunLockError as e:  # another run writes this out_dir
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return BUSY
    except NonFiniteLossError as e:  # ran and diverged
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return FAILED
    return OK if result["stopped"] in ("done", "max_steps_per_run", "signal", "launcher_gone") else FAILED


if __name__ == "__main__":
    sys.exit(main())
