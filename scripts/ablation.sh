#!/usr/bin/env bash
# The reward ablation of EXPERIMENTS.md: sparse / base / advice x hp paper / fast x 3 seeds on
# `small` for both tasks, and one seed of hp fast on `paper`; each run has a wall-clock cap
# (--max-wall-s), then a 1000-episode Monte Carlo evaluation on seeds 7,000,000.. (eval.json).
# Runs already finished are skipped and a run that was stopped resumes from its checkpoint, so
# the script can be re-run until everything is done. One run at a time (one core).
#   bash scripts/ablation.sh [small|paper|all]
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${SKYDROP:-target/release/skydrop}
ROOT=${ABLATION_DIR:-runs/ablation}
WHICH=${1:-all}
EPISODES_SMALL=${EPISODES_SMALL:-300}
# hp paper's updates are ~50x fewer per env step: it gets the same wall-clock cap and as many
# episodes as fit (Table 1's K = 100 makes 300 small episodes a matter of seconds).
EPISODES_SMALL_HP_PAPER=${EPISODES_SMALL_HP_PAPER:-3000}
CAP_SMALL=${CAP_SMALL:-120}
EPISODES_PAPER=${EPISODES_PAPER:-300}
CAP_PAPER=${CAP_PAPER:-240}
mkdir -p "$ROOT"

one() { # preset task reward hp seed episodes cap
  local preset=$1 task=$2 reward=$3 hp=$4 seed=$5 eps=$6 cap=$7
  local dir="$ROOT/$preset-$task-$reward-$hp-s$seed"
  if [[ ! -f "$dir/actor.safetensors" ]]; then
    if [[ -d "$dir/checkpoints" ]] && ls "$dir/checkpoints" | grep -q '^ep'; then
      "$BIN" train --resume "$dir" >>"$dir.log" 2>&1
    else
      rm -rf "$dir"
      "$BIN" train --task "$task" --preset "$preset" --reward "$reward" --env offline \
        --hp "$hp" --seed "$seed" --episodes "$eps" --max-wall-s "$cap" \
        --checkpoint-every 25 --out "$dir" >"$dir.log" 2>&1
    fi
  fi
  if [[ ! -f "$dir/eval.json" ]]; then
    "$BIN" eval --task "$task" --preset "$preset" --model "$dir/actor.safetensors" \
      --episodes 1000 --seed-base 7000000 --json "$dir/eval.json" --out "$dir/eval" \
      >>"$dir.log" 2>&1
  fi
  echo "$dir: $(tail -n1 "$dir/metrics.csv" | cut -d, -f2,5,11) eval $(grep -o '"success_rate": [0-9.]*' "$dir/eval.json")"
}

if [[ $WHICH == small || $WHICH == all ]]; then
  for task in aiming guidance; do
    for hp in fast paper; do
      for seed in 1 2 3; do
        for reward in sparse base advice; do
          eps=$EPISODES_SMALL
          [[ $hp == paper ]] && eps=$EPISODES_SMALL_HP_PAPER
          one small "$task" "$reward" "$hp" "$seed" "$eps" "$CAP_SMALL"
        done
      done
    done
  done
fi
if [[ $WHICH == paper || $WHICH == all ]]; then
  for task in aiming guidance; do
    for reward in sparse base advice; do
      one paper "$task" "$reward" fast 1 "$EPISODES_PAPER" "$CAP_PAPER"
    done
  done
fi
