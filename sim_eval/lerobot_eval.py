"""LeRobot's own LIBERO harness (`lerobot-eval`), offline, with the project's LIBERO setup:

    python -m sim_eval.lerobot_eval --policy.path=DIR --env.type=libero --env.task=libero_spatial \
        --env.task_ids='[0]' --eval.n_episodes=10 --eval.batch_size=1 --env.observation_height=128 \
        --env.observation_width=128 --output_dir=outputs/lerobot_eval [--policy.device=cpu]

Every argument is lerobot-eval's (`lerobot-eval --help`). What this wrapper adds is `setup_libero()` at import
time, in the main process and in every env worker (gymnasium's async env workers re-import `__main__`):
without it LIBERO's first import asks for its config on stdin (EOFError) and a missing asset sends it to
download (no network). The policy folder comes from `python -m train.export CKPT --out DIR --format lerobot
--lerobot-inputs libero` (LeRobot's LIBERO images and 8-D state). The plugin (lerobot_policy_gwm_vla) is found
by lerobot-eval itself.
"""

from __future__ import annotations

import os
import sys

from common.libero_offline import setup_libero

os.environ.setdefault("HF_HUB_OFFLINE", "1")
setup_libero()


def main(argv: list[str] | None = None) -> None:
    from lerobot.scripts.lerobot_eval import main as lerobot_eval_main

    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    lerobot_eval_main()


if __name__ == "__main__":
    main()
