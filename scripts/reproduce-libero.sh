#!/usr/bin/env bash
# The paper's campaigns on the carrier stale by training (docs/sim-results/libero-campaigns.md):
# its properties, the breaking campaign with a target swap and a spatial relation, the ablations and
# the redirect term, and the preserving side (style, the gate's 2 x 2 design, every preserving family,
# the mask study, the background shift on a carrier fine-tuned on its probe view, and the shifts on a
# carrier trained with colour jitter and probe views). Resumable: run it again after a kill and every campaign continues where it stopped.
#   scripts/reproduce-libero.sh [OUT]         (default OUT=runs/libero)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/libero}
mkdir -p "$OUT"
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
cargo build --release
BAS=target/release/bas
CARRIER=assets/carrier-libero-grid4-lf10-d80
TASKS=object_bbq_sauce,object_butter,object_chocolate_pudding,object_milk
BREAKS=break:target_object,break:spatial_relation
EXECUTE=8 # the whole chunk per query, as OpenVLA-OFT on LIBERO

# 1. What the carrier is: clean / control per task, New / Old / Other under each break (800 episodes).
[[ -f $OUT/properties.json ]] ||
  $BAS sim carrier-report --carrier $CARRIER --execute $EXECUTE --episodes 20 --json "$OUT/properties.json"

# 2. The headline breaking campaign (README, docs/sim-results/breaking-ten): all ten LIBERO-Object tasks
#    (the set fixed before looking), clean / control / both breaks, frozen / core / random (the core's
#    residual turned by one random rotation per episode) / random_per_row (the earlier control), seeds
#    {7, 11, 19, 23} x 15 episodes (n = 60 per task and cell, 600 pooled; the budget that fits one session here). The core is the committed one; it was made
#    by the two commands below (set REMAKE_CORE=1 to make it again into $OUT/ckpt-ten and use that).
ALL=$(cd assets/tasks && ls object_*.toml | sed 's/\.toml$//' | paste -sd, -)
CORE_TEN=assets/sim-checkpoint-libero-d80
if [[ ${REMAKE_CORE:-0} == 1 ]]; then
  [[ -f $OUT/records-ten.json ]] || $BAS sim collect --carrier $CARRIER --task "$ALL" --rollouts 40 --out "$OUT/records-ten.json"
  [[ -f $OUT/ckpt-ten/calibrator.json ]] || $BAS train --records "$OUT/records-ten.json" --out "$OUT/ckpt-ten" --action-dim 7 --quiet
  CORE_TEN=$OUT/ckpt-ten
fi
$BAS eval --carrier $CARRIER --checkpoint $CORE_TEN --task "$ALL" --conditions clean,control,$BREAKS \
  --arms frozen,core,random,random_per_row --episodes 15 --execute $EXECUTE --out "$OUT/breaking-ten"
$BAS report --campaign "$OUT/breaking-ten" --out "$OUT/breaking-ten/report.md"

# 3. The earlier campaigns on four tasks (bbq sauce, butter, chocolate pudding, milk: chosen in session 13
#    as the four most stale of the ten; their rows were not kept). Triplets on the four tasks, the core,
#    its ablations and the redirect term (seconds each).
[[ -f $OUT/records.json ]] || $BAS sim collect --carrier $CARRIER --task $TASKS --rollouts 40 --out "$OUT/records.json"
train() { [[ -f $OUT/$1/calibrator.json ]] || $BAS train --records "$OUT/records.json" --out "$OUT/$1" --action-dim 7 --quiet "${@:2}"; }
train ckpt
train ckpt-without-consistency --preset paper_without_consistency
train ckpt-without-separation --preset paper_without_separation
train ckpt-margin-only --lambda-imitation 0 --lambda-consistency 0
train ckpt-redirect --lambda-redirect 1

# Breaking: 4 tasks x clean / control / both breaks x frozen / core / random, 4 seeds x 50.
$BAS eval --carrier $CARRIER --checkpoint "$OUT/ckpt" --task $TASKS --conditions clean,control,$BREAKS \
  --arms frozen,core,random --execute $EXECUTE --out "$OUT/swap"
# The ablations and the redirect term on the same scenes (the core's own cells are in 3).
$BAS eval --carrier $CARRIER --checkpoint "$OUT/ckpt" --task $TASKS --conditions clean,control,$BREAKS \
  --arms "without_consistency=core@$OUT/ckpt-without-consistency,without_separation=core@$OUT/ckpt-without-separation,margin_only=core@$OUT/ckpt-margin-only,redirect=core@$OUT/ckpt-redirect" \
  --execute $EXECUTE --out "$OUT/ablations"
# Preserving and the gate's 2 x 2 design: meaning kept or changed, with and without the style shift.
$BAS eval --carrier $CARRIER --checkpoint "$OUT/ckpt" --task $TASKS \
  --conditions clean,style,break:target_object,break:target_object+style \
  --arms frozen,pres --execute $EXECUTE --out "$OUT/preserving"
# Every preserving family with the gate's phase counted per chunk (assets/serve/gate-chunks.toml), and
#    the mask-corruption study under style (1 seed x 50 per task).
GATE=assets/serve/gate-chunks.toml
$BAS eval --carrier $CARRIER --checkpoint "$OUT/ckpt" --task $TASKS --seeds 7 --serve-config $GATE \
  --conditions clean,illumination,style,clutter,noise_margin,noise_hard,viewpoint,layout,paraphrase,redundant \
  --arms frozen,pres --execute $EXECUTE --out "$OUT/families"
for m in ground-truth iou:0.5 missed-target random none; do
  $BAS eval --carrier $CARRIER --checkpoint "$OUT/ckpt" --task $TASKS --seeds 7 --serve-config $GATE \
    --conditions style --arms pres --mask "$m" --execute $EXECUTE --out "$OUT/mask-${m/:/-}"
done
# The preserving side on a carrier that has seen its probe view (d80 fine-tuned with half its demo
# frames as canonical probe views, docs/sim-results/libero-campaigns.md): the background shift (the
# table alone restyled, what Eq. 5 can undo) and style, with breaks for the gate's 2 x 2 design; then
# its probe view's action executed on every chunk (what an always-right gate could give).
# A second carrier's properties, triplet records and core, each once: prepare NAME CARRIER.
prepare() {
  [[ -f $OUT/$1-properties.json ]] ||
    $BAS sim carrier-report --carrier "$2" --execute $EXECUTE --episodes 20 --json "$OUT/$1-properties.json"
  [[ -f $OUT/$1-records.json ]] ||
    $BAS sim collect --carrier "$2" --task $TASKS --rollouts 40 --out "$OUT/$1-records.json"
  [[ -f $OUT/$1-ckpt/calibrator.json ]] ||
    $BAS train --records "$OUT/$1-records.json" --out "$OUT/$1-ckpt" --action-dim 7 --quiet
}
PROBE_CARRIER=assets/carrier-libero-d80-probe
prepare probe $PROBE_CARRIER
$BAS eval --carrier $PROBE_CARRIER --checkpoint "$OUT/probe-ckpt" --task $TASKS --seeds 7 --serve-config $GATE \
  --probe canonical --conditions clean,background,style,break:target_object,break:target_object+background \
  --arms frozen,pres --execute $EXECUTE --out "$OUT/background"
$BAS eval --carrier $PROBE_CARRIER --checkpoint "$OUT/probe-ckpt" --task $TASKS --seeds 7 --episodes 10 \
  --serve-config assets/serve/probe-always.toml --probe canonical --conditions clean,background --arms pres \
  --execute $EXECUTE --backend in-process --out "$OUT/probe-always"
# The carrier trained from scratch with openpi's colour jitter and half its demo frames as canonical
# probe views (session 15): a calibration run on seed 3 (its gaps give assets/serve/gate-action.toml),
# then clean / background / style with the reference gate, the fitted gate and the probe view always.
JIT_CARRIER=assets/carrier-libero-probe-jitter
prepare jitter $JIT_CARRIER
JIT="--carrier $JIT_CARRIER --checkpoint $OUT/jitter-ckpt --task $TASKS --probe canonical --conditions clean,background,style --execute $EXECUTE"
$BAS eval $JIT --seeds 3 --episodes 10 --serve-config $GATE --arms pres --backend in-process --out "$OUT/jitter-fit"
$BAS eval $JIT --seeds 7 --serve-config $GATE --arms frozen,pres --out "$OUT/jitter-reference-gate"
$BAS eval $JIT --seeds 7 --serve-config assets/serve/gate-action.toml --arms pres --out "$OUT/jitter-action-gate"
$BAS eval $JIT --seeds 7 --serve-config assets/serve/probe-always.toml --arms pres --out "$OUT/jitter-probe-always"
# The always-open blend by the action gap (alpha 1, no phase limit: tau > 0 on every chunk): seed 7, the
# held-out seed 11, and with the core under a meaning change (the 2 x 2 design, full = core + pres).
BLEND=assets/serve/blend-action-gap.toml # always open (not an evidence gate)
$BAS eval $JIT --seeds 7 --serve-config $BLEND --arms pres --out "$OUT/jitter-blend-action-gap"
$BAS eval $JIT --seeds 11 --serve-config $BLEND --arms frozen,pres --out "$OUT/jitter-blend-action-gap-seed11"
$BAS eval --carrier $JIT_CARRIER --checkpoint "$OUT/jitter-ckpt" --task $TASKS --probe canonical --execute $EXECUTE \
  --seeds 7 --conditions clean,background,break:spatial_relation,break:spatial_relation+background \
  --serve-config $BLEND --arms frozen,core,full --out "$OUT/jitter-2x2"
for d in swap ablations preserving families background jitter-{reference-gate,action-gate,probe-always,blend-action-gap,blend-action-gap-seed11,2x2}; do
  $BAS report --campaign "$OUT/$d" --out "$OUT/$d/report.md" --plots "$OUT/$d"
done
echo "reports: $OUT/{swap,ablations,preserving,families,background,jitter-*}/report.md; masks: $OUT/mask-*/campaign.json; carriers: $OUT/{,probe-,jitter-}properties.json"
