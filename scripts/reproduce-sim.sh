#!/usr/bin/env bash
# The simulated reproduction end to end (docs/reproduction.md).
# Every step is resumable or cheap to redo; campaigns continue where they stopped.
#   scripts/reproduce-sim.sh [OUT]            (default OUT=runs/sim)
# RETRAIN=1 also retrains the carrier and the core into OUT instead of using assets/.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/sim}
mkdir -p "$OUT"
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
cargo build --release
BAS=target/release/bas
CARRIER=assets/carrier
CKPT=assets/sim-checkpoint
TASKS=object_milk,object_ketchup

if [[ "${RETRAIN:-0}" == 1 ]]; then
  CARRIER=$OUT/carrier
  CKPT=$OUT/checkpoint
  $BAS sim train-carrier --demos 40 --val-demos 4 --epochs 25 --eval-episodes 10 --out "$CARRIER"
fi
[[ -f $OUT/records.json ]] || $BAS sim collect --carrier "$CARRIER" --task $TASKS --rollouts 40 --out "$OUT/records.json"
if [[ "${RETRAIN:-0}" == 1 ]]; then
  $BAS train --records "$OUT/records.json" --out "$CKPT" --action-dim 7 --quiet
fi
# Ablations and the redirect term (beyond the reference) on the same records.
train() { [[ -f $OUT/$1/calibrator.json ]] || $BAS train --records "$OUT/records.json" --out "$OUT/$1" --action-dim 7 --quiet "${@:2}"; }
train ckpt-without-consistency --preset paper_without_consistency
train ckpt-without-separation --preset paper_without_separation
train ckpt-margin-only --lambda-imitation 0 --lambda-consistency 0
train ckpt-redirect --lambda-redirect 1

# 1. Breaking: two target swaps x clean/control/break x frozen/core/random, 4 seeds x 50 episodes.
$BAS eval --carrier "$CARRIER" --checkpoint "$CKPT" --task $TASKS --out "$OUT/swap"
# 2. Ablations and the redirect term on the break condition (1 seed x 50).
$BAS eval --carrier "$CARRIER" --checkpoint "$CKPT" --task $TASKS --seeds 7 --conditions clean,control,break \
  --arms "core,without_consistency=core@$OUT/ckpt-without-consistency,without_separation=core@$OUT/ckpt-without-separation,margin_only=core@$OUT/ckpt-margin-only,redirect=core@$OUT/ckpt-redirect" \
  --out "$OUT/ablations"
# 3. Preserving: every preserving family, frozen vs pres vs full (1 seed x 50).
$BAS eval --carrier "$CARRIER" --checkpoint "$CKPT" --task $TASKS --seeds 7 \
  --conditions clean,illumination,style,clutter,noise_margin,noise_hard,viewpoint,layout,paraphrase,redundant \
  --arms frozen,pres,full --out "$OUT/preserving"
# 4. The gate in the 2 x 2 design: meaning kept or changed, with and without a visual shift.
$BAS eval --carrier "$CARRIER" --checkpoint "$CKPT" --task $TASKS --seeds 7 --conditions clean,style,break,break+style \
  --arms frozen,pres --out "$OUT/gate-2x2"
# 5. Mask corruption on the style shift (pres, 1 seed x 50 per mask).
for m in ground-truth iou:0.7 iou:0.5 missed-target random none; do
  $BAS eval --carrier "$CARRIER" --checkpoint "$CKPT" --task $TASKS --seeds 7 --conditions style --arms pres \
    --mask "$m" --out "$OUT/mask-${m/:/-}"
done
for d in swap ablations preserving gate-2x2; do $BAS report --campaign "$OUT/$d" --out "$OUT/$d/report.md" --plots "$OUT/$d"; done
echo "reports: $OUT/{swap,ablations,preserving,gate-2x2}/report.md; mask study: $OUT/mask-*/campaign.json"
