"""Flies one episode of a skydrop Gymnasium env with given actions and prints every
observation, reward and flag exactly (float32 / float64 bit patterns) as JSON, for
tests/gym_binding.rs to compare with `skydrop train`'s env.

usage: gym_trace.py '{"id": ..., "kwargs": {...}, "seed": N, "actions": [...]}'
"""

import json
import sys

import gymnasium as gym
import numpy as np

import skydrop.gym  # noqa: F401  (registers the ids)

spec = json.loads(sys.argv[1])
env = gym.make(spec["id"], **spec.get("kwargs", {}))
obs, _ = env.reset(seed=spec["seed"])
rows = [{"obs": obs.view(np.uint32).tolist()}]
for a in spec["actions"]:
    obs, reward, terminated, truncated, info = env.step(np.array([a], dtype=np.float32))
    rows.append({
        "obs": obs.view(np.uint32).tolist(),
        "reward": np.float64(reward).view(np.uint64).item(),
        "terminated": terminated,
        "truncated": truncated,
        "outcome": info.get("outcome"),
    })
    if terminated or truncated:
        break
print(json.dumps(rows))
