#!/usr/bin/env bash
# The "Base policy" diagnosis table (docs/base-policy.md): Stage 0 `none` and the privileged ego
# planner under each change, training seeds 0 1 2 on one benchmark (seed 0's), every row evaluated
# on all 240 val clips at the paper's protocol (T 0.6 / top-p 0.98, 6 samples) and greedily. Two
# processes side by side, one thread each; ≈ 2 h on 2 cores (AVX-512). Results: OUT/results.tsv.
#
#   scripts/base_policy_diagnosis.sh [OUT]        (default runs/diagnosis; needs target/release/lcdrive)
#
# The rows start from the configs/demo.toml of the commit before the recipe changed (ViT trained
# from scratch in Stage 0, no route command, 750 steps) with each change `--set` on top.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/diagnosis}
B=$PWD/target/release/lcdrive
mkdir -p "$OUT"/logs
OUT=$(cd "$OUT" && pwd)
# The pre-recipe demo config, with the keys the recipe added set back to their defaults.
cat configs/demo.toml > "$OUT/demo.toml"
BASE=(--set vit.trainable=true --set vla.route_command=false --set privileged.route_command=false
      --set train.stage0.steps=750 --set train.token_noise=0 --set train.val_clips=240 --set train.val_ade_clips=0)
export RAYON_NUM_THREADS=1
[ -f "$OUT/data/manifest.json" ] || "$B" data synth --config "$OUT/demo.toml" --out "$OUT/data" > "$OUT/logs/synth.log"
[ -f "$OUT/codebook.safetensors" ] || "$B" codebook fit --config "$OUT/demo.toml" --data "$OUT/data" --out-file "$OUT/codebook.safetensors" > "$OUT/logs/codebook.log"
[ -f "$OUT/vit/pretrain_report.json" ] || "$B" train vit --config "$OUT/demo.toml" --data "$OUT/data" --out "$OUT/vit" > "$OUT/logs/vit.log"

row() { # NAME SEED SETS... : Stage 0 none, then both evaluations; one line in results.tsv
    local name=$1 seed=$2; shift 2
    local sets=("${BASE[@]}")
    for a in "$@"; do sets+=(--set "$a"); done
    local vit=()
    [[ " $* " == *" vit.trainable=false "* ]] && vit=(--vit-dir "$OUT/vit")
    local run="$OUT/r/$name-s$seed" log="$OUT/logs/$name-s$seed"
    "$B" train stage0 --variant none --config "$OUT/demo.toml" "${sets[@]}" --seed "$seed" --data "$OUT/data" \
        --codebook "$OUT/codebook.safetensors" --out "$run" --resume "${vit[@]}" > "$log.train.log" 2>&1
    "$B" eval --config "$OUT/demo.toml" "${sets[@]}" --seed "$seed" --data "$OUT/data" --split val --planner model \
        --run "$run" --out "$OUT/e/$name-s$seed" --latency 0 > "$log.eval.log" 2>&1
    "$B" eval --config "$OUT/demo.toml" "${sets[@]}" --set sampling.temperature=0 --set eval.samples=1 --seed "$seed" \
        --data "$OUT/data" --split val --planner model --run "$run" --out "$OUT/e/$name-s$seed-greedy" --latency 0 \
        > "$log.evalg.log" 2>&1
    local a g r m
    a=$(grep -m1 '^| none' "$log.eval.log" | awk -F'|' '{print $3}')
    g=$(grep -m1 '^| none' "$log.evalg.log" | awk -F'|' '{print $3}')
    r=$(tail -n 1 "$run/metrics.jsonl" | grep -o '"val_reg_ade":[0-9.]*' | cut -d: -f2 || true)
    # The ADE of the samples' pose-wise mean (the first occurrence is the overall summary's).
    m=$(grep -o '"mean_plan_ade": *[0-9.]*' "$OUT/e/$name-s$seed/eval.json" | head -n 1 | grep -o "[0-9.]*$" || true)
    echo -e "$name\ts$seed\tT0.6=$a\tmean-of-samples=${m:-}\tgreedy=$g\treg=${r:-}\t$*" >> "$OUT/results.tsv"
}
privileged() { # NAME SEED SETS...
    local name=$1 seed=$2; shift 2
    local sets=("${BASE[@]}")
    for a in "$@"; do sets+=(--set "$a"); done
    local run="$OUT/r/$name-s$seed"
    "$B" train privileged --inputs ego --config "$OUT/demo.toml" "${sets[@]}" --seed "$seed" --data "$OUT/data" \
        --out "$run" --resume > "$OUT/logs/$name-s$seed.log" 2>&1
    "$B" eval --config "$OUT/demo.toml" "${sets[@]}" --data "$OUT/data" --split val --planner model --run "$run" \
        --out "$OUT/e/$name-s$seed" --latency 0 > "$OUT/logs/$name-s$seed.eval.log" 2>&1
    echo -e "$name\ts$seed\tADE=$(grep -m1 '^| priv' "$OUT/logs/$name-s$seed.eval.log" | awk -F'|' '{print $3}')\t$*" \
        >> "$OUT/results.tsv"
}
F=(vit.trainable=false)
L=(train.stage0.steps=4000)
R=(vit.trainable=false vla.route_command=true train.token_noise=0.15)
jobs=()
for s in 0 1 2; do
    jobs+=("row scratch-750 $s")
    jobs+=("row frozen-750 $s ${F[*]}")
    jobs+=("row frozen-4000 $s ${F[*]} ${L[*]}")
    jobs+=("row frozen-4000-command $s ${F[*]} ${L[*]} vla.route_command=true")
    jobs+=("row no-camera-4000 $s vla.cameras=false ${L[*]}")
    jobs+=("row regression-only-4000 $s ${F[*]} ${L[*]} vla.regression_weight=1 vla.regression_only=true")
    jobs+=("privileged ego-mlp-4000 $s ${L[*]}")
    jobs+=("privileged ego-mlp-4000-command $s ${L[*]} privileged.route_command=true")
    jobs+=("row recipe-4000 $s ${R[*]} ${L[*]}")
    jobs+=("row recipe-8000 $s ${R[*]} train.stage0.steps=8000")
    jobs+=("privileged ego-mlp-8000-command $s train.stage0.steps=8000 privileged.route_command=true")
done
jobs+=("row recipe-4000-token-noise-0.3 0 ${R[*]} ${L[*]} train.token_noise=0.3")
jobs+=("row recipe-4000-token-noise-0.5 0 ${R[*]} ${L[*]} train.token_noise=0.5")
jobs+=("row scratch-4000 0 ${L[*]}")
jobs+=("row frozen-8000 0 ${F[*]} train.stage0.steps=8000")
jobs+=("row frozen-4000-batch32 0 ${F[*]} ${L[*]} train.stage0.batch=32")
jobs+=("row frozen-4000-ego-one-token 0 ${F[*]} ${L[*]} vla.ego_tokens=1")
jobs+=("row frozen-4000-regression-aux 0 ${F[*]} ${L[*]} vla.regression_weight=1")
jobs+=("row frozen-4000-token-noise 0 ${F[*]} ${L[*]} train.token_noise=0.15")
export -f row privileged
export B OUT
export BASE_STR="${BASE[*]}"
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'BASE=($BASE_STR); {}'
