"""skydrop's tasks as Gymnasium environments: ``import skydrop.gym`` registers

- ``skydrop/SmallGuidance-v0``, ``skydrop/SmallAiming-v0``, ``skydrop/PaperGuidance-v0``,
  ``skydrop/PaperAiming-v0``: one task, the env ``skydrop train`` steps;
- ``skydrop/SmallMission-v0``, ``skydrop/PaperMission-v0``: a whole mission (guidance, the
  hand-over on entering R_tgt, aiming, the release and the payload falling in the SITL until
  it reports the impact), as ``skydrop eval --task mission`` flies it.

``gymnasium.make(id, reward="sparse"|"base"|"advice"|{...}, obs_spec=..., sim={...},
link=None|"udpout:HOST:PORT", render_mode=None|"rgb_array", link_latency_ms=0.0,
impact_model="cached"|"live"|"live-mean")``; the last two are the companion's ``skydrop fly
--link-latency-ms`` (decide from the state predicted for when an action acts) and
``--impact-model`` (``live``: the impact predictor follows the newest WIND, gust included;
``live-mean``: it follows the vehicle in the WIND low-pass filtered; ``skydrop fly`` and
``eval`` default to it, the envs to ``cached`` as ``skydrop train`` does). The env is the Rust env
itself (offline, or over a lockstep ``skydrop-sitl`` link), not a re-implementation: for
the same seed and actions it gives exactly the observations, rewards and flags of
``skydrop train``'s env.

- ``reset(seed=N)`` flies scenario N (use N >= 7,000,000 for evaluation: training never
  draws those); without a seed, scenarios are drawn from the env's ``np_random`` below
  7,000,000.
- ``step(a)``: ``a`` is the normalised N_z in [-1, 1], float32, shape (1,) (N_z = N_z max x
  a; out-of-range values are clipped, non-finite ones fly wings level).
- Observations are float32 with the model card's scales (``env.unwrapped.obs_names``,
  ``obs_scales``). A mission observes ``[phase, eq10 (zeros in aiming), aiming spec (zeros
  in guidance)]``.
- ``terminated``: a terminal state (success, breach, out of area, missed); ``truncated``:
  the step limit T (bootstrap through it), as in the trainer.
- ``info``: ``task``, ``steps``, ``outcome`` (when it ended), ``time_s`` (since the reset), ``n_m``/``e_m``/
  ``h_m``, ``groundspeed_m_s``, ``d_los_m``, ``phi_los_rad``, ``predicted_impact_error_m``,
  ``min_threat_edge_m``; ``release_error_m`` at a release; a mission adds ``handed_over``,
  ``real_impact_error_m`` and ``success`` (the verdict of ``skydrop fly``).
"""

import json

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space

from . import _skydrop

#: Scenario seeds training draws from (evaluation uses 7,000,000 and up).
TRAIN_SEEDS = 7_000_000

PRESETS = ("small", "paper")
TASKS = ("guidance", "aiming", "mission")


def _reward_json(reward):
    if isinstance(reward, str):
        if reward not in ("sparse", "base", "advice"):
            raise ValueError(f"reward {reward!r}: sparse, base, advice, or a dict of RewardParams fields")
        return json.dumps({"kind": reward})
    if isinstance(reward, dict):
        return json.dumps(reward)
    raise TypeError("reward: a name (sparse, base, advice) or a dict")


def _sim_json(sim):
    if sim is None:
        return None
    if not isinstance(sim, dict):
        raise TypeError("sim: a dict of [sim] fields (eta_turn, wind_ne_m_s, gust_std_m_s, latency_ms, ranges...)")
    return json.dumps(sim)


def _seed32(seed):
    seed = int(seed)
    if not 0 <= seed < 2**32:
        raise ValueError(f"seed {seed}: scenario seeds are 32-bit (0 <= seed < 2**32)")
    return seed


class SkydropEnv(gym.Env):
    """One skydrop task or a whole mission (see the module doc)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, preset="small", task="guidance", reward="base", obs_spec=None, sim=None,
                 link=None, render_mode=None, render_size=(1400, 1000), link_latency_ms=0.0,
                 impact_model="cached"):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: None or 'rgb_array'")
        self._env = _skydrop.Env(preset, task, _reward_json(reward), obs_spec, _sim_json(sim), link,
                                 float(link_latency_ms), impact_model)
        self.preset, self.mission = preset, task == "mission"
        dim = self._env.obs_dim
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.render_mode = render_mode
        self.render_size = tuple(render_size)
        self.obs_names = list(self._env.obs_names)
        self.obs_scales = list(self._env.obs_scales)
        self.obs_spec = self._env.obs_spec
        self.nz_max = self._env.nz_max

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if options and "scenario" in options:
            scenario = _seed32(options["scenario"])
        elif seed is not None:
            scenario = _seed32(seed)
        else:
            scenario = int(self.np_random.integers(0, TRAIN_SEEDS))
        obs = self._env.reset(scenario)
        return obs, {"scenario_seed": scenario, "task": self._env.task}

    def step(self, action):
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"action of shape {np.shape(action)}: one value (the normalised N_z)")
        obs, reward, terminated, truncated, info = self._env.step(float(a[0]))
        return obs, float(reward), bool(terminated), bool(truncated), info

    def expert_action(self, guide="expert"):
        """The hand-written expert's (or ``tangent`` guide's) action in the current state, as
        the trainer's teacher computes it: an ``np.float32`` array of shape (1,)."""
        return np.array([self._env.expert_action(guide)], dtype=np.float32)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        w, h = self.render_size
        buf = self._env.render_rgb(w, h)
        return np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)


class SkydropVectorEnv(VectorEnv):
    """N offline envs of one task stepped natively in one call (the GIL released), with
    next-step autoreset as Gymnasium's vector envs: the step after an episode ended resets
    that env (its action is ignored; reward 0, no flags). ``reset(seed=S)`` flies scenarios
    S, S+1, ..., S+N-1; later episodes draw from ``np_random`` (seeded by S)."""

    def __init__(self, num_envs, preset="small", task="guidance", reward="base", obs_spec=None,
                 sim=None, render_mode=None, link_latency_ms=0.0, impact_model="cached", **kwargs):
        if task == "mission":
            raise ValueError("the vector env steps one task (guidance or aiming); use SyncVectorEnv for missions")
        if render_mode is not None:
            raise ValueError("the native vector env does not render; use SyncVectorEnv")
        self._venv = _skydrop.VecEnv(int(num_envs), preset, task, _reward_json(reward), obs_spec,
                                     _sim_json(sim), float(link_latency_ms), impact_model)
        self.num_envs = int(num_envs)
        dim = self._venv.obs_dim
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {"render_modes": [], "autoreset_mode": _next_step()}
        self.render_mode = None
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._obs = np.zeros((self.num_envs, dim), dtype=np.float32)
        self._np_random = None

    def _draw(self):
        return int(self.np_random.integers(0, TRAIN_SEEDS))

    def reset(self, *, seed=None, options=None):
        self._np_random, _ = gym.utils.seeding.np_random(seed)
        seeds = [(_seed32(seed + i) if seed is not None else self._draw()) for i in range(self.num_envs)]
        for i, s in enumerate(seeds):
            self._obs[i] = self._venv.reset_one(i, s)
        self._ended[:] = False
        return self._obs.copy(), {"scenario_seed": np.array(seeds, dtype=np.int64)}

    def step(self, actions):
        a = np.ascontiguousarray(np.asarray(actions, dtype=np.float32).reshape(self.num_envs))
        restarted = self._ended.copy()
        for i in np.flatnonzero(restarted):
            self._venv.reset_one(int(i), self._draw())
        obs, rew, term, trunc, outcomes = self._venv.step(a, ~restarted)
        self._obs = obs
        self._ended = term | trunc
        infos = {}
        if self._ended.any():
            infos["outcome"] = np.array(outcomes, dtype=object)
            infos["_outcome"] = self._ended.copy()
        return obs, rew, term, trunc, infos


def _next_step():
    mode = getattr(gym.vector, "AutoresetMode", None)
    return mode.NEXT_STEP if mode is not None else "next_step"


def _register():
    for preset in PRESETS:
        for task in TASKS:
            env_id = f"skydrop/{preset.capitalize()}{task.capitalize()}-v0"
            if env_id in gym.registry:
                continue
            gym.register(
                id=env_id,
                entry_point="skydrop.gym:SkydropEnv",
                kwargs={"preset": preset, "task": task},
                vector_entry_point=None if task == "mission" else "skydrop.gym:SkydropVectorEnv",
            )


_register()
