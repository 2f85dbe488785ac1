#!/usr/bin/env bash
# One prepared benchmark run for a machine with one NVIDIA GPU (H100 class), under 8 minutes.
#
# The nuScenes-size setting on synthetic data: a small synthetic world of 6 cameras at 360 x 640 generated into
# a temporary folder, ResNet-50 planner of width 256 (8 heads), bf16 autocast, the paper's batch of 8 (8 GPUs x 1
# sample in the paper: the global batch on one GPU), DynFlowDrive with K = 5 on all modes and cached VAE latents,
# the small VAE built untrained from the seed with four blocks, so that its latent is 8x smaller than the image as
# an SD VAE's (the compute per step is that of a pretrained one). Prints training samples/s, peak GPU memory, the
# step breakdown, FLOPs and host-device syncs per step, inference FPS at batch 1 (the paper: 13.6 FPS for its full
# model on one RTX 4090), loader vs training throughput, the flow rollout's scaling, the NavSim-size 256-mode step,
# and the DynFlowDrive / vanilla ratios; a summary at the end.
#
# Usage, from anywhere, the package installed (pip install -e .):
#   bash bench/gpu.sh 2>&1 | tee gpu.log
#   GPU_SH_TINY=1 bash bench/gpu.sh       # everything shrunk (tiny images, batch 2, few steps): checks the wiring
#                                         # in a few minutes on a CPU
# Each benchmark runs under its own time limit; one that fails or runs out is reported and the next one runs.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH=.
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
start=$(date +%s)

if [[ "${GPU_SH_TINY:-0}" == 1 ]]; then
  height=32 width=56 scenes=2 seconds=4 batch=2 steps=2 warmup=1 breakdown=1 calls=3 repeats=2 loader=5
  rollout=(--batch 2 --modes 6 64 --steps 1 3 --repeats 1) navsim_batch=2 navsim_modes=64 limit=300
else
  height=360 width=640 scenes=4 seconds=10 batch=8 steps=20 warmup=3 breakdown=3 calls=20 repeats=10 loader=40
  rollout=(--batch 16 --repeats 5) navsim_batch=16 navsim_modes=256 limit=120
fi
model=(model.backbone=resnet50 model.width=256 model.heads=8 "vae.block_out_channels=[32,64,64,64]")

deadline=$(( start + 460 ))  # every benchmark ends before 8 minutes in all
run() {  # run NAME SECONDS COMMAND...: time-limited, output kept in $work/NAME.log, failures reported
  local name=$1 seconds=$2
  shift 2
  local left=$(( deadline - $(date +%s) ))
  (( left < seconds )) && seconds=$left
  echo
  echo "=== $name ($(( $(date +%s) - start )) s elapsed)"
  if (( seconds < 10 )); then
    echo "=== $name SKIPPED (the 8-minute budget is spent)"
    return
  fi
  timeout "$seconds" "$@" 2>&1 | grep -v "USDT\|gpuGetDeviceCount" | tee "$work/$name.log"
  local status=${PIPESTATUS[0]}
  [[ $status == 0 ]] || echo "=== $name FAILED (exit $status; 124: over its ${seconds} s limit)"
}

echo "=== machine"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
python -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
device=$(python -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")
cores=$(getconf _NPROCESSORS_ONLN)

cat > "$work/world.yaml" <<EOF
world:
  image_height: $height
  image_width: $width
  scene_seconds: $seconds
  cameras: nuscenes
  workers: $(( cores < 8 ? cores : 8 ))
EOF
run generate "$limit" dynflowdrive generate --config "$work/world.yaml" --out "$work/world" \
  --train-scenes "$scenes" --val-scenes 1 --test-scenes 0 --quiet
data="$work/world"

common=(--device "$device" --bf16 --set "${model[@]}")
run train_step "$limit" python bench/bench_train_step.py --data "$data" --batch "$batch" --steps "$steps" \
  --warmup "$warmup" --breakdown-steps "$breakdown" --flops --sync-debug "${common[@]}"
run train_step_channels_last "$limit" python bench/bench_train_step.py --data "$data" --batch "$batch" \
  --steps "$steps" --warmup "$warmup" --breakdown-steps 0 --channels-last "${common[@]}"
run inference_bf16 "$limit" python bench/bench_inference.py --data "$data" --batch 1 --batches "$calls" \
  --repeats "$repeats" "${common[@]}"
run inference_fp32 "$limit" python bench/bench_inference.py --data "$data" --batch 1 --batches "$calls" \
  --repeats "$repeats" --device "$device" --set "${model[@]}"
run data_vs_step "$limit" python bench/bench_data_vs_step.py "$data" --workers $(( cores < 8 ? cores : 8 )) \
  --batch "$batch" --batches "$loader" --steps "$steps" --warmup "$warmup" "${common[@]}"
run rollout "$limit" python bench/bench_rollout.py --device "$device" "${rollout[@]}"
run navsim_modes "$limit" python bench/bench_train_step.py --batch "$navsim_batch" --steps "$steps" \
  --warmup "$warmup" --breakdown-steps "$breakdown" --device "$device" --bf16 \
  --set model.num_modes="$navsim_modes"

echo
echo "=== summary ($(( $(date +%s) - start )) s in all; full output above)"
grep -h "^machine" "$work/train_step.log" 2>/dev/null | head -1
for name in train_step train_step_channels_last navsim_modes; do
  echo "-- $name"
  grep -h "training samples/s\|^ratio\|peak GPU\|GFLOP\|host-device syncs" "$work/$name.log" 2>/dev/null
done
for name in inference_bf16 inference_fp32; do
  echo "-- $name (batch 1: samples/s = FPS)"
  grep -h "samples/s" "$work/$name.log" 2>/dev/null
done
echo "-- data_vs_step"
grep -h "loader\|^ratio" "$work/data_vs_step.log" 2>/dev/null
echo "-- rollout"
grep -h "exponent" "$work/rollout.log" 2>/dev/null
