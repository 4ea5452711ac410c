#!/usr/bin/env python3
"""Env steps per second of the skydrop Gymnasium binding on small guidance (median of 5
runs of 1.5 s each, a constant action, episodes reset as they end).

usage: python scripts/bench_gym.py   (in a venv with `pip install ./python`)
"""

import platform
import statistics
import time

import gymnasium as gym
import numpy as np

import skydrop.gym  # noqa: F401


def rate(step, reset, per_call, seconds=1.5):
    reset()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += per_call
    return n / (time.perf_counter() - t0)


def single(make):
    env = make()
    a = np.zeros(1, dtype=np.float32)

    def step():
        _, _, te, tr, _ = env.step(a)
        if te or tr:
            env.reset()

    return lambda: rate(step, lambda: env.reset(seed=1), 1)


def vector(env, n):
    a = np.zeros((n, 1), dtype=np.float32)
    return lambda: rate(lambda: env.step(a), lambda: env.reset(seed=1), n)


cases = [
    ("SkydropEnv (unwrapped)", single(lambda: skydrop.gym.SkydropEnv("small", "guidance"))),
    ("gymnasium.make", single(lambda: gym.make("skydrop/SmallGuidance-v0"))),
    ("SyncVectorEnv x 8", vector(gym.vector.SyncVectorEnv([lambda: gym.make("skydrop/SmallGuidance-v0")] * 8), 8)),
    ("native vector env x 64", vector(gym.make_vec("skydrop/SmallGuidance-v0", num_envs=64, vectorization_mode="vector_entry_point"), 64)),
]
print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}, gymnasium {gym.__version__}")
print("| env | steps/s (median of 5) |")
print("|---|---|")
for name, f in cases:
    print(f"| {name} | {statistics.median(f() for _ in range(5)):,.0f} |")
