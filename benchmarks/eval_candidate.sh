#!/bin/bash
# A trained multi-view file against adaptive LightGlue and the shipped default, as issue 28
# judges one: the quadruplets of the real validation scenes, SfM on their wide-baseline subsets
# and on the whole sets (tuning split), matches before verification, then the reported Strecha
# scenes and speed. Each step writes out/bench/eval_TAG/STEP.md and is skipped when that exists
# (delete it to redo the step), so the script resumes after a session ends.
#
#   bash benchmarks/eval_candidate.sh out/training/v4/run/comatcher_mv_best.pt v4 [0.95]
#
# The file is first exported as the shipped one is (fp16, compact, the depth threshold given:
# out/training/TAG/export/TAG_dDD.pt). Runs go to out/bench/runs/<scene>/disk_comatcher_TAG-dDD;
# the shipped default's runs are disk_comatcher_real-d95 (subsets, Strecha) and disk_comatcher.
# Every groupwise run has the pipeline's pass gates (0.1-0.4 since 2026-12-24). With GATES="X
# ..." also the gate below at each X (matcher.pass_min_overlap) on the whole tuning sets, the
# candidate's and the shipped file's runs (disk_comatcher_TAG-dDD-gateX, disk_comatcher_gateX);
# none by default. Last statue-of-liberty (bench_collections.py: the shipped default,
# LightGlue and the candidate, out/bench_collections).
set -u
cd "$(dirname "$0")/.."
W=${1:?the best.pt of a training run}
TAG=${2:?a name for the candidate, e.g. v4}
DEPTH=${3:-0.95}
[ -f "$W" ] || { echo "$W does not exist: pass a training run's best file"; exit 2; }
export PYTHONUNBUFFERED=1
PY=.venv/bin/python
B="$PY benchmarks"
E=out/bench/eval_$TAG; mkdir -p "$E"
D=d${DEPTH#0.}
F=out/training/$TAG/export/${TAG}_$D.pt
SUFFIX=$TAG-$D
SHIPPED=groupmatch/weights/comatcher_disk.pt
# the export records the file it came from: another file under the same TAG is exported again
# (the steps' tables are the old file's: delete out/bench/eval_TAG to evaluate the new one)
SOURCE="$W $(sha1sum < "$W" | cut -d' ' -f1)"
if [ ! -f "$F" ] || [ "$(cat "$F.source" 2>/dev/null)" != "$SOURCE" ]; then
  if [ -f "$F" ] && ls "$E"/*.md > /dev/null 2>&1; then
    echo "$E holds the tables of another file than $W: move it away to evaluate this one"; exit 2
  fi
  mkdir -p "$(dirname "$F")"
  $PY -c "from pathlib import Path; from groupmatch.models.comatcher import CoMatcher; \
from groupmatch.training.train import export_weights; \
export_weights(CoMatcher(mv_weights='$W', depth_confidence=$DEPTH), Path('$F'))" || exit 1
  echo "$SOURCE" > "$F.source"
fi
. benchmarks/eval_steps.sh
# the shipped default's runs the later steps compare with (a new out/ lacks them); LightGlue's
# runs come from the sfm and strecha steps, which redo them beside the candidate
if step base; then
  $B/bench_reconstruct.py --scenes milk-wide kangaroo-wide fountain-P11 Herz-Jesus-P8 \
    --methods disk+comatcher --reuse-features --weights "$SHIPPED" --correlation \
    --suffix real-d95 --work out/bench --json "$E/base.json" > "$E/base.tmp" 2> "$E/base.err"
  finish base $?
fi
if step quads; then
  $B/bench_quadruplets.py --split real-val --threads 2 --comatcher \
    "{\"mv_weights\": \"$SHIPPED\"}" "{\"mv_weights\": \"$F\"}" > "$E/quads.tmp" 2> "$E/quads.err"
  finish quads $?
fi
if step sfm; then  # LightGlue again first: its matching time and the file's back to back
  $B/bench_reconstruct.py --scenes milk-wide kangaroo-wide --methods disk+lightglue disk+comatcher \
    --reuse-features --weights "$F" --correlation --suffix "$SUFFIX" --work out/bench \
    --json "$E/sfm.json" > "$E/sfm.tmp" 2> "$E/sfm.err"
  finish sfm $?
fi
if step seeds; then
  $B/bench_sfm_seeds.py --work out/bench --scenes milk-wide kangaroo-wide --seeds 0 1 2 \
    --methods disk_lightglue disk_comatcher_real-d95 "disk_comatcher_$SUFFIX" \
    --json "$E/seeds.json" > "$E/seeds.tmp" 2> "$E/seeds.err"
  finish seeds $?
fi
# matches before verification against the true cameras, once the candidate's runs exist there
precision() {
  local name=$1; shift
  if step "$name"; then
    $B/bench_match_precision.py --work out/bench --scenes "$@" --pose-seeds 20 \
      --methods disk_lightglue disk_comatcher_real-d95 "disk_comatcher_$SUFFIX" \
      > "$E/$name.tmp" 2> "$E/$name.err"
    finish "$name" $?
  fi
}
precision precision-milk milk-wide kangaroo-wide
if step strecha; then
  $B/bench_reconstruct.py --scenes fountain-P11 Herz-Jesus-P8 --methods disk+lightglue disk+comatcher \
    --reuse-features --weights "$F" --correlation --suffix "$SUFFIX" --work out/bench \
    --json "$E/strecha.json" > "$E/strecha.tmp" 2> "$E/strecha.err"
  finish strecha $?
fi
if step strecha-seeds; then
  $B/bench_sfm_seeds.py --work out/bench --scenes fountain-P11 Herz-Jesus-P8 --seeds 0 1 2 \
    --methods disk_lightglue disk_comatcher_real-d95 "disk_comatcher_$SUFFIX" \
    --json "$E/strecha-seeds.json" > "$E/strecha-seeds.tmp" 2> "$E/strecha-seeds.err"
  finish strecha-seeds $?
fi
precision precision-fountain fountain-P11 Herz-Jesus-P8
# the whole validation sets as collections (43 and 29 photos; most of milk's pipeline pairs are
# look-alikes, statue-of-liberty's failure): LightGlue and the shipped default, then the file
# (the features of an earlier run there when one exists, as every other step)
if step all-base; then
  $B/bench_reconstruct.py --scenes milk-all kangaroo-all --methods disk+lightglue disk+comatcher \
    --reuse-features --work out/bench --json "$E/all-base.json" > "$E/all-base.tmp" 2> "$E/all-base.err"
  finish all-base $?
fi
if step all; then
  $B/bench_reconstruct.py --scenes milk-all kangaroo-all --methods disk+comatcher --reuse-features \
    --weights "$F" --correlation --suffix "$SUFFIX" --work out/bench \
    --json "$E/all.json" > "$E/all.tmp" 2> "$E/all.err"
  finish all $?
fi
if step all-seeds; then
  $B/bench_sfm_seeds.py --work out/bench --scenes milk-all kangaroo-all --seeds 0 1 2 \
    --methods disk_lightglue disk_comatcher "disk_comatcher_$SUFFIX" \
    --json "$E/all-seeds.json" > "$E/all-seeds.tmp" 2> "$E/all-seeds.err"
  finish all-seeds $?
fi
if step speed; then
  $B/bench_comatcher_speed.py --points 1024 2048 --sources 3 4 --repeats 5 \
    --weights "$F" "$SHIPPED" > "$E/speed.tmp" 2> "$E/speed.err"
  finish speed $?
fi
# other gates below on the tuning collections: the candidate's and the shipped file's runs
GATES=${GATES:-}
gated=()
for X in $GATES; do
  for who in candidate shipped; do
    if [ $who = candidate ]; then name=$SUFFIX-gate$X; weights=(--weights "$F" --correlation)
    else name=gate$X; weights=(); fi
    gated+=("disk_comatcher_$name")
    if step "gate-$who-$X"; then
      $B/bench_reconstruct.py --scenes milk-all kangaroo-all --methods disk+comatcher \
        --reuse-features "${weights[@]}" --pass-min-overlap "$X" --suffix "$name" --work out/bench \
        --json "$E/gate-$who-$X.json" > "$E/gate-$who-$X.tmp" 2> "$E/gate-$who-$X.err"
      finish "gate-$who-$X" $?
    fi
  done
done
if [ -n "$GATES" ] && step gate-seeds; then
  $B/bench_sfm_seeds.py --work out/bench --scenes milk-all kangaroo-all --seeds 0 1 2 \
    --methods disk_lightglue disk_comatcher "disk_comatcher_$SUFFIX" "${gated[@]}" \
    --json "$E/gate-seeds.json" > "$E/gate-seeds.tmp" 2> "$E/gate-seeds.err"
  finish gate-seeds $?
fi
# internet photos (a training scene of versions 3 and 4: not held out)
if step statue; then
  $B/bench_collections.py --scenes statue-of-liberty --methods default lightglue variant \
    --weights "$F" --suffix "$SUFFIX" --work out/bench_collections \
    > "$E/statue.tmp" 2> "$E/statue.err"
  finish statue $?
fi
