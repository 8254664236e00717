#!/usr/bin/env bash
# The main job on the embedded default (README, command 1), end to end on this machine:
#   1. ingest  robosuite's shipped Lift teleop demos, replayed and rendered (agentview + wrist), verified
#   2. cache   VGGT-Omega tokens of the wrist view (only when VGGT_CHECKPOINT points at a local checkpoint)
#   3. train   the debug recipe (tiny GWM-VLA) for a few steps on the ingested data, then export the policy
#   4. eval    LIBERO-Spatial in robosuite: the scripted expert (harness check) and the exported policy
# Environment knobs: DEMO_OUT (outputs/demo), DEMO_RESOLUTION (128), DEMO_LIMIT_STEPS (0 = whole demos),
# DEMO_TRAIN_STEPS (20), DEMO_EVAL_STEPS (60), VGGT_CHECKPOINT (unset = no cache, world-model loss off).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$HOME/.local/bin:$PATH"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
OUT="${DEMO_OUT:-outputs/demo}"
RES="${DEMO_RESOLUTION:-128}"
DS="$OUT/lift_dataset"
run() { echo "+ $*" >&2; uv run --locked "$@"; }

run pipeline demo --out "$OUT" --resolution "$RES" --limit-steps "${DEMO_LIMIT_STEPS:-0}" --workers 2

CACHE_ARGS=()
if [ -n "${VGGT_CHECKPOINT:-}" ]; then
  run pipeline cache-vggt "$DS" --checkpoint "$VGGT_CHECKPOINT" --target-view wrist --resolution 256 --dtype int8
  CACHE_DIR=$(ls -d "$DS"/caches/*/ | head -n 1)
  CACHE_ARGS=("--data.caches=${CACHE_DIR%/}" "--model.world_model.num_patches=256" "--model.world_model.token_dim=2048")
else
  echo "[cache] VGGT_CHECKPOINT is not set: no token cache, the world-model loss stays off (set it to a local" \
       "vggt_omega_1b_512.pt to run this stage)" >&2
fi

STATE_DIM=$(uv run --locked python -c "import json,sys; print(len(json.load(open(sys.argv[1]))['spec']['state_names']))" "$DS/dataset.json")
run python train/pretrain.py --config debug --data.roots="$DS" --out_dir="$OUT/train" \
    --steps="${DEMO_TRAIN_STEPS:-20}" --model.state_dim="$STATE_DIM" "${CACHE_ARGS[@]}"
run python -m train.export "$OUT/train/checkpoints" --out "$OUT/policy"

run python sim_eval/run.py --policy scripted --suite libero_spatial --tasks 0 --trials 1 --out "$OUT/eval_scripted"
run python sim_eval/run.py --policy "checkpoint:$OUT/policy" --suite libero_spatial --tasks 0 --trials 1 \
    --max-steps "${DEMO_EVAL_STEPS:-60}" --out "$OUT/eval_policy"
echo "done: dataset $DS, policy $OUT/policy, evaluation $OUT/eval_scripted/summary.md and $OUT/eval_policy/summary.md"
