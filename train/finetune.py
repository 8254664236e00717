"""Fine-tuning entry: starts from a pretrain checkpoint (`--checkpoint.init_from=<dir>`, model weights only;
optimizer, schedule and data order start fresh) with its own recipe, e.g. DROID -> LIBERO:

    torchrun --nproc_per_node=8 train/finetune.py --config paper_finetune_libero \\
        --checkpoint.init_from=outputs/paper_pretrain_droid/checkpoints/step_00100000
"""

import sys
from pathlib import Path

if __name__ == "__main__":  # run as a script: import the package `train`, not this folder's modules
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    sys.path.insert(0, str(here.parent))

from train.cli import main

if __name__ == "__main__":
    sys.exit(main(None, default_recipe="paper_finetune_libero", require_init=True))
