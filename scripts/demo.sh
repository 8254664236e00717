#!/usr/bin/env bash
# The main job on the embedded default (README, command 1): the whole method end to end on this machine,
#   collect  scripted-expert demos of LIBERO-Spatial task 0 on NEW initial states (not the 50 official ones)
#   ingest   -> dataset shards, verified
#   cache    VGGT-Omega wrist-view tokens: the embedded random-init encoder (VGGT_CHECKPOINT=... for the real one)
#   train    torchrun --nproc_per_node=2 train/pretrain.py --config main_job, L = L_action + 0.1 L_wm
#   export   safetensors policy
#   eval     the learned policy, noop and the scripted expert on the official init states of the task
#   report   OUT/report.md (success of each, wall time of every stage) and OUT/loss.png
# Knobs (environment): DEMO_OUT (outputs/main_job), DEMO_EPISODES (40), DEMO_STEPS (1500),
# DEMO_TRIALS (20; "all" = 50), DEMO_BASELINE_TRIALS (10), DEMO_TASKS (0), DEMO_RESOLUTION (128), DEMO_WORKERS (2), DEMO_NPROC (2),
# DEMO_WM_WEIGHT (0.1), DEMO_STATE_KEYS (ee_pos,gripper_states,joint_states), VGGT_CHECKPOINT. Extra arguments go to scripts/main_job.py (see --help).
# Rerunning the same command resumes every stage.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$HOME/.local/bin:$PATH"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec uv run --locked python scripts/main_job.py "$@"
