#!/bin/bash
# The pass gate (matcher.pass_min_overlap) with the shipped file, resumable: first the tuning
# split (the whole real validation sets, milk-all and kangaroo-all, as collections): LightGlue,
# the default, and the default gated at each X of GATES (default "0.1 0.2"), then three
# verification and mapping seeds over all of them (gate-seeds.md, the table X is chosen by).
# Given the chosen X, then the reported scenes with it: fountain-P11 and Herz-Jesus-P8 (three
# seeds) and statue-of-liberty (bench_collections.py, which needs its COLMAP reference,
# benchmarks/build_real_reference.py). Tables in out/bench/eval_gate/STEP.md; a step whose table
# exists is skipped (delete it to redo the step).
#
#   bash benchmarks/eval_gate.sh        # tuning
#   bash benchmarks/eval_gate.sh 0.1    # then the reported scenes with the chosen X
set -u
cd "$(dirname "$0")/.."
CHOSEN=${1:-}
export PYTHONUNBUFFERED=1
B=".venv/bin/python benchmarks"
E=out/bench/eval_gate; mkdir -p "$E"
. benchmarks/eval_steps.sh
if step all-base; then
  $B/bench_reconstruct.py --scenes milk-all kangaroo-all --methods disk+lightglue disk+comatcher \
    --work out/bench --json "$E/all-base.json" > "$E/all-base.tmp" 2> "$E/all-base.err"
  finish all-base $?
fi
GATES=${GATES:-0.1 0.2}
gated=()
for X in $GATES; do
  gated+=("disk_comatcher_gate$X")
  if step "gate-$X"; then
    $B/bench_reconstruct.py --scenes milk-all kangaroo-all --methods disk+comatcher \
      --reuse-features --pass-min-overlap "$X" --suffix "gate$X" --work out/bench \
      --json "$E/gate-$X.json" > "$E/gate-$X.tmp" 2> "$E/gate-$X.err"
    finish "gate-$X" $?
  fi
done
if step gate-seeds; then
  $B/bench_sfm_seeds.py --work out/bench --scenes milk-all kangaroo-all --seeds 0 1 2 \
    --methods disk_lightglue disk_comatcher "${gated[@]}" \
    --json "$E/gate-seeds.json" > "$E/gate-seeds.tmp" 2> "$E/gate-seeds.err"
  finish gate-seeds $?
fi
[ -n "$CHOSEN" ] || exit 0
X=$CHOSEN
if step "strecha-$X"; then
  $B/bench_reconstruct.py --scenes fountain-P11 Herz-Jesus-P8 --methods disk+lightglue disk+comatcher \
    --work out/bench --json "$E/strecha-$X.json" > "$E/strecha-$X.tmp" 2> "$E/strecha-$X.err" &&
  $B/bench_reconstruct.py --scenes fountain-P11 Herz-Jesus-P8 --methods disk+comatcher \
    --reuse-features --pass-min-overlap "$X" --suffix "gate$X" --work out/bench \
    --json "$E/strecha-gate-$X.json" >> "$E/strecha-$X.tmp" 2>> "$E/strecha-$X.err"
  finish "strecha-$X" $?
fi
if step "strecha-seeds-$X"; then
  $B/bench_sfm_seeds.py --work out/bench --scenes fountain-P11 Herz-Jesus-P8 --seeds 0 1 2 \
    --methods disk_lightglue disk_comatcher "disk_comatcher_gate$X" \
    --json "$E/strecha-seeds-$X.json" > "$E/strecha-seeds-$X.tmp" 2> "$E/strecha-seeds-$X.err"
  finish "strecha-seeds-$X" $?
fi
REF=out/real/statue-of-liberty/reference.h5  # the pseudo ground truth its AUC is against
if [ ! -f "$REF" ]; then
  echo "statue-$X needs $REF: build it first with benchmarks/build_real_reference.py" \
    "--config configs/train_comatcher_real.yaml --scenes statue-of-liberty"
  exit 2
fi
if step "statue-$X"; then
  $B/bench_collections.py --scenes statue-of-liberty --methods default lightglue variant \
    --pass-min-overlap "$X" --suffix "gate$X" --work out/bench_collections \
    > "$E/statue-$X.tmp" 2> "$E/statue-$X.err"
  finish "statue-$X" $?
fi
