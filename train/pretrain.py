"""Pretraining entry: `[torchrun --nproc_per_node=N] train/pretrain.py --config <recipe> [--a.b=value ...]`.

Recipes: train/recipes.py (debug, paper_pretrain_droid, ...). See docs/training.md.
"""

import sys
from pathlib import Path

if __name__ == "__main__":  # run as a script: import the package `train`, not this folder's modules
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    sys.path.insert(0, str(here.parent))

from train.cli import main

if __name__ == "__main__":
    sys.exit(main(None, default_recipe="debug"))
