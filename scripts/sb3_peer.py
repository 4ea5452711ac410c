#!/usr/bin/env python3
"""Stable-Baselines3 as the peer: SB3's TD3 and SAC on skydrop's own envs (the Gymnasium
binding, `python/`), each trained actor exported with `skydrop.export` and evaluated by
`skydrop eval` on the same 1000 evaluation seeds as skydrop's own runs (EXPERIMENTS.md
section 3 and "SB3 peer").

Needs torch and stable-baselines3 (installed only for this script, never by the test suite)
and the skydrop package (`pip install ./python`) in the same Python:

    python scripts/sb3_peer.py --algos td3,sac --tasks guidance,aiming --seeds 1,2,3 \
        --nets default,fast --out runs/sb3

Per run: `skydrop/Small<Task>-v0` with reward `advice` (skydrop's best hp-fast reward in
section 3), the env-step budget of skydrop's hp-fast advice runs of section 3 (guidance
120,000, aiming 90,000: their mean env steps), torch on 1 thread (as `skydrop train`);
`default` = SB3's defaults (TD3 [400, 300], SAC [256, 256], ReLU), `fast` = skydrop's hp-fast
sizes and settings (actor and critic 64 -> 128 -> 128, lr 3e-4, batch 128, tau 0.005, gamma
0.998 guidance / 0.95 aiming, learning starts 2,000 / 10,000, one update per 2 env steps,
policy delay 2; ReLU, SB3's activation for both nets; random warm-up, not skydrop's expert).
Writes `OUT/<algo>-<net>-<task>-s<seed>/` (the actor + card, `train.csv` of episodes, the
eval JSON), then `OUT/results.csv` and `OUT/results.md` over every finished run under OUT.
"""

import argparse
import csv
import json
import os
import pathlib
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np

import skydrop
import skydrop.gym  # noqa: F401

ROOT = pathlib.Path(__file__).resolve().parents[1]
BUDGET = {"guidance": 120_000, "aiming": 90_000}


def make_model(algo, net, task, env, seed):
    import torch.nn as nn
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    cls = {"td3": TD3, "sac": SAC}[algo]
    if net == "default":
        return cls("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    fast = dict(
        learning_rate=3e-4,
        batch_size=128,
        tau=0.005,
        gamma=0.998 if task == "guidance" else 0.95,
        learning_starts=2_000 if task == "guidance" else 10_000,
        train_freq=2,
        gradient_steps=1,
        buffer_size=200_000,
        policy_kwargs=dict(net_arch=dict(pi=[64, 128, 128], qf=[64, 128, 128]), activation_fn=nn.ReLU),
    )
    if algo == "td3":
        fast.update(policy_delay=2, action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)))
    return cls("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **fast)


def actor_layers(algo, model):
    """The deterministic actor as (W, b) pairs and its hidden activation."""
    def lin(m):
        return (m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy())

    if algo == "td3":
        mods = [m for m in model.policy.actor.mu.modules() if type(m).__name__ == "Linear"]
        return [lin(m) for m in mods], "relu"
    # SAC: latent_pi (Linear + ReLU ...) then mu; the deterministic action is tanh(mu).
    mods = [m for m in model.policy.actor.latent_pi.modules() if type(m).__name__ == "Linear"]
    return [lin(m) for m in mods] + [lin(model.policy.actor.mu)], "relu"


class Progress:
    """Episode outcomes from `info["outcome"]`: rolling success over 100 episodes and the
    first env step / wall second it reaches 90 % and 95 %."""

    def __init__(self):
        self.rows, self.window, self.t0 = [], [], time.time()
        self.first = {0.9: None, 0.95: None}

    def on_episode(self, step, outcome):
        self.window = (self.window + [outcome == "success"])[-100:]
        rate = sum(self.window) / len(self.window)
        wall = time.time() - self.t0
        self.rows.append((len(self.rows) + 1, step, outcome, rate, wall))
        if len(self.window) == 100:
            for k in self.first:
                if self.first[k] is None and rate >= k:
                    self.first[k] = (step, wall)


def callback(progress):
    from stable_baselines3.common.callbacks import BaseCallback

    class CB(BaseCallback):
        def _on_step(self):
            for info, done in zip(self.locals["infos"], self.locals["dones"]):
                if done:
                    progress.on_episode(self.num_timesteps, info.get("outcome"))
            if self.num_timesteps % 10_000 == 0 and progress.rows:
                ep, _, _, rate, wall = progress.rows[-1]
                print(f"  {self.num_timesteps} steps, episode {ep}, rolling success {rate:.2f}, {wall:.0f} s",
                      file=sys.stderr, flush=True)
            return True

    return CB()


def evaluate(skydrop_bin, model_path, task, episodes, out_json):
    cmd = [str(skydrop_bin), "eval", "--task", task, "--preset", "small", "--model", str(model_path),
           "--episodes", str(episodes), "--seed-base", "7000000", "--json", str(out_json)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")
    return json.load(open(out_json))


def run(args, algo, net, task, seed):
    import torch

    torch.set_num_threads(1)
    name = f"{algo}-{net}-{task}-s{seed}"
    d = pathlib.Path(args.out) / name
    model_path = d / f"{name}-{task}.safetensors"
    done = d / "eval.json"
    if done.exists():
        return json.load(open(d / "summary.json"))
    d.mkdir(parents=True, exist_ok=True)
    env = gym.make(f"skydrop/Small{task.capitalize()}-v0", reward="advice")
    model = make_model(algo, net, task, env, seed)
    progress = Progress()
    budget = args.steps or BUDGET[task]
    t0 = time.time()
    model.learn(total_timesteps=budget, callback=callback(progress))
    wall = time.time() - t0
    layers, act = actor_layers(algo, model)
    skydrop.export(layers, model_path, preset="small", task=task, activation=act, reward="advice",
                   training={"library": "stable-baselines3", "algorithm": algo.upper(), "net": net,
                             "seed": seed, "env_steps": budget, "updates": int(model._n_updates),
                             "wall_time_s": round(wall, 1), "command": " ".join(sys.argv)})
    e = evaluate(args.skydrop, model_path, task, args.eval_episodes, done)
    with open(d / "train.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "env_step", "outcome", "success_rate_100", "wall_s"])
        w.writerows(progress.rows)
    s = {
        "run": name, "algo": algo, "net": net, "task": task, "seed": seed,
        "env_steps": budget, "updates": int(model._n_updates), "wall_s": round(wall, 1),
        "updates_per_s": round(model._n_updates / wall, 1),
        "steps_to_90": progress.first[0.9][0] if progress.first[0.9] else None,
        "wall_to_90": round(progress.first[0.9][1], 1) if progress.first[0.9] else None,
        "steps_to_95": progress.first[0.95][0] if progress.first[0.95] else None,
        "wall_to_95": round(progress.first[0.95][1], 1) if progress.first[0.95] else None,
        "final_success_100": round(progress.rows[-1][3], 3) if progress.rows else None,
        "mc_success": e["success_rate"], "mc_ci95": e["success_ci95"],
    }
    json.dump(s, open(d / "summary.json", "w"), indent=1)
    return s


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", default="td3,sac")
    p.add_argument("--tasks", default="guidance,aiming")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--nets", default="default,fast")
    p.add_argument("--steps", type=int, default=None, help="env steps per run (default: the section 3 budgets)")
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument("--out", default="runs/sb3")
    p.add_argument("--skydrop", default=os.environ.get("SKYDROP_BIN", ROOT / "target" / "release" / "skydrop"))
    args = p.parse_args()
    # Seeds outermost: an interrupted sweep (re-run it: finished runs are skipped) has whole
    # seeds of every configuration.
    for seed in [int(s) for s in args.seeds.split(",")]:
        for task in args.tasks.split(","):
            for algo in args.algos.split(","):
                for net in args.nets.split(","):
                    s = run(args, algo, net, task, seed)
                    print(json.dumps(s), flush=True)
    # The tables cover every finished run under OUT, this invocation's and earlier ones.
    out = pathlib.Path(args.out)
    rows = [json.load(open(f)) for f in sorted(out.glob("*/summary.json"))]
    rows.sort(key=lambda s: (s["task"], s["algo"], s["net"], s["seed"]))
    keys = list(rows[0])
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: "-" if v is None else (f"{v:,}" if isinstance(v, int) else str(v))  # noqa: E731
    lines = ["| run | env steps | wall s | updates/s | steps to 90 % (wall s) | steps to 95 % (wall s) | final success(100) | Monte Carlo success [95 % CI] |",
             "|---|---|---|---|---|---|---|---|"]
    for s in rows:
        lines.append(
            f"| {s['run']} | {fmt(s['env_steps'])} | {s['wall_s']} | {s['updates_per_s']} | "
            f"{fmt(s['steps_to_90'])} ({fmt(s['wall_to_90'])}) | {fmt(s['steps_to_95'])} ({fmt(s['wall_to_95'])}) | "
            f"{fmt(s['final_success_100'])} | {s['mc_success']:.3f} [{s['mc_ci95'][0]:.3f}, {s['mc_ci95'][1]:.3f}] |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
