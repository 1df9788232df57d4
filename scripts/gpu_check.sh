#!/usr/bin/env bash
# The GPU check: one run of a few minutes with binaries built elsewhere (building on the GPU
# machine would spend its time). Writes OUT/gpu_check.json and prints a summary.
#
#   # here (no GPU): build once
#   eval "$(scripts/cuda_toolkit.sh --env)"
#   CARGO_TARGET_DIR=target/cuda-build cargo build --release --features cuda
#   CARGO_TARGET_DIR=target/cuda-build cargo test --release --features cuda --no-run --test composite_ops
#   # on the GPU machine
#   scripts/gpu_check.sh --bin target/cuda-build/release/lcdrive --tests target/cuda-build/release/deps --out $OUT
#   # dry run of the same steps on the CPU at tiny scale (checks the script, not the GPU)
#   scripts/gpu_check.sh --bin target/release/lcdrive --device cpu --paper configs/tiny.toml --out /tmp/gc
#
# Steps: (1) the device tests (`composite_ops` with LCDRIVE_TEST_DEVICE: the tiny pipeline on the
# device against the CPU's fused kernels); (2) one Stage-0 step of `configs/tiny.toml` on the device
# and on the CPU from the same seed: loss, gradient norm and the weights after the step compared;
# (3) `--paper` (configs/paper.toml) Stage-0 training steps on the device: tokens/s and model FLOP
# utilisation against the GPU's bf16 dense peak; (4) latent-CoT generation latency at batch 1 and
# throughput at batch 8; (5) GRPO steps with G = 8.
set -euo pipefail
cd "$(dirname "$0")/.."

bin=target/cuda-build/release/lcdrive
tests=""
device=cuda:0
paper=configs/paper.toml
out=target/gpu_check
while [ $# -gt 0 ]; do
    case "$1" in
        --bin) bin=$2; shift 2 ;;
        --tests) tests=$2; shift 2 ;;
        --device) device=$2; shift 2 ;;
        --paper) paper=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        *) echo "unknown argument $1" >&2; exit 2 ;;
    esac
done
bin=$(realpath "$bin")
mkdir -p "$out"
out=$(realpath "$out")
log="$out/log.txt"
: > "$log"
export LD_LIBRARY_PATH="${CUDA_ROOT:-/nonexistent}/lib:${LD_LIBRARY_PATH:-}"

# The CUDA build links the driver (libcuda.so.1, from the GPU's driver, >= 580 for CUDA 13) and
# the CUDA 13 runtime libraries; the machine must have them (cuBLASLt alone is 515 MB, more than a
# device call can carry). Say what is missing before spending the machine's minutes.
missing=$(ldd "$bin" 2> /dev/null | awk '/not found/ {print $1}' | tr '\n' ' ')
if [ -n "$missing" ]; then
    echo "gpu_check: $bin needs libraries this machine lacks: $missing" | tee -a "$log" >&2
    { nvidia-smi 2>&1 | head -15; ls -d /usr/local/cuda* /usr/lib/x86_64-linux-gnu/libcublas* 2>&1; } | tee -a "$log" >&2
    exit 3
fi

step() { # name, command...: run, log, record seconds and status
    local name=$1; shift
    local t0=$(date +%s%N) rc=0
    echo "== $name: $*" >> "$log"
    "$@" >> "$log" 2>&1 || rc=$?
    local t1=$(date +%s%N)
    echo "$name $rc $(( (t1 - t0) / 1000000 ))" >> "$out/steps.txt"
    [ $rc -eq 0 ] || echo "!! $name failed (rc $rc), see $log" >&2
    return 0
}
: > "$out/steps.txt"

if command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$out/gpu.txt" 2>> "$log" || true
fi

# (1) Device tests.
if [ -n "$tests" ]; then
    for t in "$tests"/composite_ops-*; do
        case "$t" in *.d) continue ;; esac
        [ -x "$t" ] && step device_tests env LCDRIVE_TEST_DEVICE="$device" "$t" --nocapture
    done
fi

# (2) One tiny Stage-0 step, device vs CPU.
tiny="$out/tiny"
rm -rf "$tiny"
step tiny_synth "$bin" data synth --config configs/tiny.toml --out "$tiny/data"
step tiny_codebook "$bin" codebook fit --config configs/tiny.toml --data "$tiny/data" --out-file "$tiny/cb.safetensors"
for run in "cpu cpu" "device $device"; do
    set -- $run
    step "tiny_step_$1" "$bin" train stage0 --variant lwm0 --config configs/tiny.toml --data "$tiny/data" \
        --codebook "$tiny/cb.safetensors" --out "$tiny/s0-$1" \
        --set model.device="$2" --set train.stage0.steps=1 --set train.stage0.log_every=1 \
        --set train.stage0.val_every=1000 --set train.stage0.checkpoint_every=1000
done

# Peak device memory of the paper-scale steps: nvidia-smi sampled every 200 ms.
if command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 > "$out/memory.txt" 2>> "$log" &
    smi=$!
    trap 'kill $smi 2> /dev/null || true' EXIT
fi

# (3) Paper-scale training steps.
p="$out/paper"
rm -rf "$p"
sets=(--set data.train_clips=64 --set data.val_clips=16 --set model.device="$device")
step paper_synth "$bin" data synth --config "$paper" "${sets[@]}" --out "$p/data"
step paper_codebook "$bin" codebook fit --config "$paper" "${sets[@]}" --data "$p/data" --out-file "$p/cb.safetensors"
# The device check times micro-batches of 8 clips (paper.toml accumulates 8 × 16 per step).
train_sets=(--set train.stage0.batch=8 --set train.stage0.accum=1 --set train.stage0.log_every=1
    --set train.stage0.val_every=1000 --set train.stage0.checkpoint_every=1000)
step paper_stage0 "$bin" train stage0 --variant lwm0 --config "$paper" "${sets[@]}" "${train_sets[@]}" \
    --set train.stage0.steps=6 --data "$p/data" --codebook "$p/cb.safetensors" --out "$p/s0"
step paper_stage1 "$bin" train stage1 --config "$paper" "${sets[@]}" \
    --set train.stage1.steps=2 --set train.stage1.batch=8 --set train.stage1.accum=1 \
    --set train.stage1.log_every=1 --set train.stage1.val_every=1000 --set train.stage1.checkpoint_every=1000 \
    --data "$p/data" --codebook "$p/cb.safetensors" \
    --init "$p/s0" --out "$p/s1"
# (4) Generation: batch-1 latency over 8 clips, batch-8 throughput.
step paper_generate "$bin" eval --planner model --run "$p/s1" --config "$paper" "${sets[@]}" \
    --set eval.batch_size=8 --set eval.samples=1 --limit 8 --latency 8 --data "$p/data" --split val \
    --out "$p/eval"
# (5) GRPO with G = 8 (4 clips × 8 completions).
step paper_grpo "$bin" train stage2 --config "$paper" "${sets[@]}" --set train.stage2.steps=3 \
    --set train.stage2.log_every=1 --set train.stage2.val_every=1000 --set train.stage2.checkpoint_every=1000 \
    --data "$p/data" --codebook "$p/cb.safetensors" --init "$p/s1" --out "$p/s2"

python3 scripts/gpu_check_summary.py "$out" "$device"
