#!/bin/bash
# A CoMatcher candidate that starts from version 3, from a bare checkout to its evaluation, in
# one resumable command: version 3 put in place as the starting file, then `groupmatch train
# --config CONFIG` (it builds what it lacks: version 2's synthetic and homography caches, each
# real scene's features, reference and labels; then the steps, checkpoints every 20), then
# benchmarks/eval_candidate.sh on the file that benchmarks/pick_candidate.py chooses (the best
# real AUC@5 among the validated steps whose look-alike matches are at most LightGlue's; else,
# or without look-alike pairs, the best file). Every step skips what is done, so after a
# session ends the same command goes on; out/ is never committed, and a new machine starts it
# again from the beginning (about 10 h on 2 cores).
#
#   setsid nohup bash benchmarks/run_candidate.sh configs/train_comatcher_v5.yaml v5 > out/logs/v5.log 2>&1 &
#
# Configs after TAG continue the run (each from the last one's file, e.g.
# configs/train_comatcher_v5_long.yaml where version 5 was not flat at its end): trained in
# turn, and the file is picked over all the runs (pick_candidate.py, each run's train.out_dir).
set -eu
cd "$(dirname "$0")/.."
CONFIG=${1:?a training config that starts from version 3, e.g. configs/train_comatcher_v5.yaml}
TAG=${2:?a name for the candidate, e.g. v5}
mkdir -p out/logs
V3=out/training/v3/comatcher_disk_v3.pt
if [ ! -f "$V3" ]; then  # the shipped file since 51f61fd (the configs' model.init)
  mkdir -p "$(dirname "$V3")"
  git show 51f61fd:groupmatch/weights/comatcher_disk.pt > "$V3.tmp" && mv "$V3.tmp" "$V3"
fi
export PYTHONUNBUFFERED=1
RUNS=()
for RUN_CONFIG in "$CONFIG" "${@:3}"; do
  echo "training $RUN_CONFIG $(date)"
  .venv/bin/groupmatch train --config "$RUN_CONFIG"
  RUNS+=("$(.venv/bin/python -c "from groupmatch.training.config import load_config; \
print(load_config('$RUN_CONFIG')['train']['out_dir'])")")
done
# the file chosen by the rule docs/models.md sets before the run (curves.pick_step)
PICK=$(.venv/bin/python benchmarks/pick_candidate.py "${RUNS[@]}")
echo "evaluation of $PICK $(date)"
bash benchmarks/eval_candidate.sh "$PICK" "$TAG"
echo "done $(date)"
