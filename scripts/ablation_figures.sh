#!/usr/bin/env bash
# The figures of EXPERIMENTS.md section 3 from runs/ablation (`python -m skydrop.sweep sweeps/ablation.toml --out runs/ablation`):
# training curves per preset/task/hp (every reward and seed in one figure, seeds sharing a
# colour) and the Monte Carlo tracks of the base and advice runs of seed 1.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${SKYDROP:-target/release/skydrop}
ROOT=${ABLATION_DIR:-runs/ablation}
FIG=${FIGURES_DIR:-docs/figures}
mkdir -p "$FIG"
for preset in small paper; do
  for task in guidance aiming; do
    for hp in fast paper; do
      dirs=()
      for reward in sparse base advice; do
        for d in "$ROOT/$preset-$task-$reward-$hp"-s*; do
          [[ -f $d/metrics.csv ]] && dirs+=("$d")
        done
      done
      ((${#dirs[@]})) || continue
      "$BIN" plot "${dirs[@]}" --out "$FIG/ablation-$preset-$task-$hp.png" \
        --title "$preset $task, hp $hp: sparse / base / advice"
    done
    for reward in base advice; do
      run="$ROOT/$preset-$task-$reward-fast-s1"
      [[ -f $run/actor.safetensors ]] || continue
      # Re-evaluated (deterministic: the same episodes as eval.json) so that the figure is
      # drawn by this build (aiming: target-relative).
      "$BIN" eval --task "$task" --preset "$preset" --model "$run/actor.safetensors" \
        --episodes 1000 --seed-base 7000000 --out "$run/eval-fig" >/dev/null
      cp "$run/eval-fig/monte_carlo.png" "$FIG/mc-$preset-$task-$reward-fast-s1.png"
    done
  done
done
