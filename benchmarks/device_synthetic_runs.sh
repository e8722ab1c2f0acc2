# Sourced (not run) by the device scripts that train on the 640x192 synthetic benchmark
# (device_matcher_check.sh, device_volume_teacher_check.sh): their shared settings and steps.
# Reads SHA, DEVICE, R, OUT, RUNS, CACHE, CONFIG, EXTRA, EVAL_SEEDS, WORKERS from the
# environment (defaults below); records the card and the commit in $R; defines
#   common      the train options of every run (triton backend, target self-attention, fp32)
#   evalset     the evaluation options (test seeds EVAL_SEEDS, the device)
#   prepare     render the benchmark's sequences into CACHE
#   train NAME MINUTES [--set ...]   one run into RUNS/NAME, its log and metrics into R
#   evaluate NAME [--scale S]        true_pose_eval.py --by-parallax --split-motion of RUNS/NAME into R
#   probe NAME                       probe_volume_use.py of RUNS/NAME into R
#   geometry NAME                    probe_geometry.py of RUNS/NAME into R (the predicted motion
#                                    against the true one, the parallax its depth explains)
#   pack                             $R (records, metrics, logs) into $OUT/json.tgz; every step
#                                    above packs when it ends and prints a timestamped line, so
#                                    a call cut off at its time limit keeps what finished (in
#                                    session 21 one that packed only at its end lost 10 minutes)
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
SHA=${SHA:-unknown}; DEVICE=${DEVICE:-cuda}; R=${R:-/tmp/R}; OUT=${OUT:-out}; RUNS=${RUNS:-/tmp/runs}
CACHE=${CACHE:-/tmp/cache}; CONFIG=${CONFIG:-configs/synthetic_benchmark.yaml}; WORKERS=${WORKERS:-4}
EXTRA=${EXTRA:-}  # more --set options for every run, e.g. "--set model.num_bins=32"
EVAL_SEEDS=${EVAL_SEEDS:-[1000,1001]}  # test sequences of the evaluations (the config's four take 2x as long)
mkdir -p "$R" "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$R/gpu.txt" 2>&1; cat "$R/gpu.txt"
echo "$SHA" > "$R/commit.txt"
# shellcheck disable=SC2206
common=(--config "$CONFIG" --set data.synthetic.cache_dir="$CACHE" --set model.attention_backend=triton
        --set model.self_attention=target --set train.precision=fp32 --set train.max_steps=1000000
        --set train.log_every=25 --set data.num_workers="$WORKERS" --device "$DEVICE" $EXTRA)
evalset=(--set data.synthetic.val_seeds="$EVAL_SEEDS" --device "$DEVICE")
START_S=$SECONDS
# Only files under 2 MiB travel back (the device returns files of at most 16 MiB: session 22's
# archive of every file in $R was refused for its size and nothing came back); the rest is named,
# and of a log that large its last 2000 lines travel as NAME.log.tail.
pack() {
  local tmp="$OUT/.json.tgz.$BASHPID" list="/tmp/pack_list.$BASHPID"
  # find counts -size in bytes here: "-size -2M" rounds up to whole MiB and would drop the files of
  # 1-2 MiB silently (the depth panels of kitti_mini.py, 1.4 MB each)
  local max=2097152 big
  while IFS= read -r big; do tail -n 2000 "$big" > "$big.tail"; done < <(find "$R" -name '*.log' -size +$((max - 1))c)
  (cd "$R" && find . -type f -size -${max}c > "$list" \
     && find . -type f -size +$((max - 1))c -printf "left out of json.tgz: %p (%s bytes)\n" >&2)
  tar czf "$tmp" -C "$R" -T "$list" 2>/dev/null; rm -f "$list"  # tar exits 1 when a log grows meanwhile
  mv -f "$tmp" "$OUT/json.tgz"
  local size; size=$(stat -c %s "$OUT/json.tgz")
  [ "$size" -le 16777216 ] || echo "json.tgz is $size bytes, over the 16 MiB the device returns: it will not come back" >&2
}
done_step() { echo "[$((SECONDS - START_S)) s] $*"; pack; }
prepare() {
  python benchmarks/synthetic_depth.py --prepare-only --config "$CONFIG" --cache "$CACHE" --render-processes 8 \
    > "$R/prep.log" 2>&1
  done_step prepared
}
train() {  # name minutes [--set ...]
  local name=$1 minutes=$2; shift 2
  python -m depthformer train "${common[@]}" --set train.max_minutes="$minutes" "$@" --run-dir "$RUNS/$name" \
    > "$R/$name.log" 2>&1
  cp "$RUNS/$name/metrics.jsonl" "$R/${name}_metrics.jsonl"
  done_step "trained $name"
}
evaluate() {  # name [true_pose_eval options]
  local name=$1; shift
  python benchmarks/true_pose_eval.py "$RUNS/$name/checkpoints/last.pt" "$@" --by-parallax --split-motion "${evalset[@]}" \
    --out "$R/${name}_true_pose.json" > "$R/${name}_eval.log" 2>&1
  done_step "evaluated $name"
}
probe() {  # name
  python benchmarks/probe_volume_use.py "$RUNS/$1/checkpoints/last.pt" "${evalset[@]}" \
    --out "$R/$1_volume_use.json" > "$R/$1_volume.log" 2>&1
  done_step "probed $1"
}
geometry() {  # name
  python benchmarks/probe_geometry.py "$RUNS/$1/checkpoints/last.pt" "${evalset[@]}" \
    --out "$R/$1_geometry.json" > "$R/$1_geometry.log" 2>&1
  done_step "geometry of $1"
}
