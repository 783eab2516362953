#!/bin/bash
# The pass gates with the shipped file, resumable. SIDE=min (the default): the gate below
# (matcher.pass_min_overlap, 0.1 by default since 2026-12-24; each X of GATES, default "0 0.2";
# 0: every pair in passes, the default until 2026-12-24; runs disk_comatcher_gateX, tables in
# out/bench/eval_gate). SIDE=max: the gate above (matcher.pass_max_overlap, 1: off; GATES
# default "0.4"; runs disk_comatcher_capX, tables in out/bench/eval_cap); the other gate stays
# at its default (both are on by default since 2026-12-24: 0.1 and 0.4, so "the default" of a
# run made since is both gates). First the tuning split (the whole real validation sets, milk-all and
# kangaroo-all, as collections): LightGlue, the default, and the default with each X, then
# three verification and mapping seeds over all of them (all-seeds.md), then the same on the
# wide-baseline subsets (milk-wide, kangaroo-wide: wide-seeds.md); X is chosen on those two.
# Given the chosen X, then the reported scenes with it: fountain-P11 and Herz-Jesus-P8 (three
# seeds) and statue-of-liberty (bench_collections.py, which needs its COLMAP reference,
# benchmarks/build_real_reference.py). A step whose table (STEP.md) exists is skipped (delete
# it to redo the step).
#
#   bash benchmarks/eval_gate.sh              # tuning
#   bash benchmarks/eval_gate.sh 0.1          # then the reported scenes with the chosen X
#   SIDE=max bash benchmarks/eval_gate.sh     # the gate above
set -u
cd "$(dirname "$0")/.."
CHOSEN=${1:-}
export PYTHONUNBUFFERED=1
B=".venv/bin/python benchmarks"
SIDE=${SIDE:-min}
case $SIDE in
  min) OPT=--pass-min-overlap TAG=gate E=out/bench/eval_gate GATES=${GATES:-0 0.2} ;;
  max) OPT=--pass-max-overlap TAG=cap E=out/bench/eval_cap GATES=${GATES:-0.4} ;;
  *) echo "SIDE must be min or max, got $SIDE" >&2; exit 2 ;;
esac
mkdir -p "$E"
. benchmarks/eval_steps.sh
gated=()
for X in $GATES; do gated+=("disk_comatcher_$TAG$X"); done
tune() {  # tune NAME SCENE...: LightGlue and the default, the default gated, then the seeds
  local name=$1 X; shift
  if step "$name-base"; then
    $B/bench_reconstruct.py --scenes "$@" --methods disk+lightglue disk+comatcher \
      --work out/bench --json "$E/$name-base.json" > "$E/$name-base.tmp" 2> "$E/$name-base.err"
    finish "$name-base" $?
  fi
  for X in $GATES; do
    if step "$name-$X"; then
      $B/bench_reconstruct.py --scenes "$@" --methods disk+comatcher --reuse-features \
        "$OPT" "$X" --suffix "$TAG$X" --work out/bench \
        --json "$E/$name-$X.json" > "$E/$name-$X.tmp" 2> "$E/$name-$X.err"
      finish "$name-$X" $?
    fi
  done
  if step "$name-seeds"; then
    $B/bench_sfm_seeds.py --work out/bench --scenes "$@" --seeds 0 1 2 \
      --methods disk_lightglue disk_comatcher "${gated[@]}" \
      --json "$E/$name-seeds.json" > "$E/$name-seeds.tmp" 2> "$E/$name-seeds.err"
    finish "$name-seeds" $?
  fi
}
tune all milk-all kangaroo-all
# the wide-baseline subsets, where the passes pay on hard true pairs the estimate puts low
tune wide milk-wide kangaroo-wide
[ -n "$CHOSEN" ] || exit 0
X=$CHOSEN
GATES=$X
gated=("disk_comatcher_$TAG$X")
tune strecha fountain-P11 Herz-Jesus-P8
REF=out/real/statue-of-liberty/reference.h5  # the pseudo ground truth its AUC is against
if [ ! -f "$REF" ]; then
  echo "statue-$X needs $REF: build it first with benchmarks/build_real_reference.py" \
    "--config configs/train_comatcher_real.yaml --scenes statue-of-liberty"
  exit 2
fi
if step "statue-$X"; then
  $B/bench_collections.py --scenes statue-of-liberty --methods default lightglue variant \
    "$OPT" "$X" --suffix "$TAG$X" --work out/bench_collections \
    > "$E/statue-$X.tmp" 2> "$E/statue-$X.err"
  finish "statue-$X" $?
fi
