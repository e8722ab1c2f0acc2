#!/bin/bash
# Issue 7's open question on real frames: the paper's §4.5 transfer setting on KITTI. A matcher
# pre-trained for PRE_MINUTES on the 640x192 synthetic benchmark (depth-supervised with the true
# poses: train.objective=matching_supervised, loss.matching_volume=1), then frozen for
# self-supervised training on the KITTI raw snippet of benchmarks/kitti_mini.py, with depth hints
# from its volume (loss.volume_hints=1) and the ratio test on: the setting in which the multi-frame
# depth beat its teacher on the synthetic benchmark with the pose network's own motion (session 24,
# benchmarks/results/pose_split_640x192_h100/ratio_test_hints_4_seeds.md). Beside it, for the same
# MINUTES (or STEPS), the same KITTI run from scratch. Both: triton backend, target self-attention,
# fp32, the 9 Eigen test frames of the snippet with Velodyne truth, every output (kitti_mini.py's
# record and depth panels). A tiny, same-drive setting: it says whether the transferred matcher
# helps on real images, not a benchmark result.
#
# Needs the snippet inside the checkout (the device receives only the checkout):
#   mkdir -p data_local && cp -r ../shared/data/kitti_raw_mini data_local/   (38 MiB; carry data_local)
#   SHA=$(git rev-parse --short HEAD) PRE_MINUTES=1.5 MINUTES=5 bash benchmarks/device_kitti_transfer_check.sh
# STEPS=N caps the KITTI runs at N steps (MINUTES stays the cap); SEEDS="0 1" runs each setting
# once per training seed (side by side: 2 x len(SEEDS) runs).
# Results: $OUT/json.tgz (records, logs, the matcher's log, depth panels) and the table of
# benchmarks/summarise_depth.py on stdout.
set -u
MINUTES=${MINUTES:-5}; PRE_MINUTES=${PRE_MINUTES:-1.5}; STEPS=${STEPS:-100000}; SEEDS=${SEEDS:-0}
KITTI=${KITTI:-data_local/kitti_raw_mini}; WORKERS=${WORKERS:-3}
IMAGES=${IMAGES:-2}  # depth panels per run, 1.4 MB each: json.tgz must stay under the device's 16 MiB
[[ $STEPS =~ ^[0-9]+$ ]] || { echo "STEPS=$STEPS: a number of steps"; exit 2; }
for s in $SEEDS; do [[ $s =~ ^[0-9]+$ ]] || { echo "SEEDS: $s is not a number"; exit 2; }; done
[ -d "$KITTI" ] || { echo "no $KITTI: copy ../shared/data/kitti_raw_mini there and carry it"; exit 2; }
echo "plan: ${PRE_MINUTES} minutes of matcher pre-training, then ${MINUTES} minutes (or $STEPS steps) of KITTI runs"
# shellcheck source=benchmarks/device_synthetic_runs.sh
source benchmarks/device_synthetic_runs.sh
prepare
train matcher "$PRE_MINUTES" --set train.objective=matching_supervised --set loss.matching_volume=1
M="$RUNS/matcher/checkpoints/last.pt"
[ -f "$M" ] || { echo "the matcher's pre-training wrote no checkpoint (see $R/matcher.log)"; pack; exit 1; }
# The KITTI runs take the model options of `common` (device_synthetic_runs.sh) but their own config
# (configs/kitti_mini.yaml: the same model as the synthetic benchmark's) and data.
kitti_common=(--set model.attention_backend=triton --set model.self_attention=target --set train.precision=fp32
              --device "$DEVICE" --workers "$WORKERS" --commit "$SHA" --threads 2 --steps "$STEPS"
              --max-minutes "$MINUTES" --data "$KITTI" --out "$R/kitti" --images "$IMAGES")
# shellcheck disable=SC2206  # EXTRA: more --set options, split on purpose
extra=($EXTRA)
kitti() {  # name seed [--set ...]
  local name=$1 seed=$2; shift 2
  python benchmarks/kitti_mini.py "${kitti_common[@]}" "${extra[@]}" --set train.seed="$seed" "$@" \
    --name "$name" --run-dir "$RUNS/$name" > "$R/$name.log" 2>&1
  done_step "trained and evaluated $name"
}
for s in $SEEDS; do
  kitti "scratch_s$s" "$s" &
  kitti "transfer_s$s" "$s" --set train.matcher_init="$M" --set train.freeze_matcher=true --set loss.volume_hints=1 &
done
wait
pack
for s in $SEEDS; do tail -3 "$R/scratch_s$s.log"; tail -3 "$R/transfer_s$s.log"; done
python benchmarks/summarise_depth.py "$R/kitti"  # last: the call fails when no run wrote its record
