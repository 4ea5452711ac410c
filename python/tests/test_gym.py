"""The skydrop package: Gymnasium registration and API, determinism, the vector envs, the
mission env, a link env, rendering, bad input, and export to `skydrop eval`."""

import csv
import json
import struct
import subprocess
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import skydrop
import skydrop.gym
from skydrop.gym import SkydropEnv, SkydropVectorEnv

IDS = [f"skydrop/{p}{t}-v0" for p in ("Small", "Paper") for t in ("Guidance", "Aiming", "Mission")]


def actions(n, scale=0.7):
    return [np.array([scale * np.sin(0.13 * i)], dtype=np.float32) for i in range(n)]


@pytest.mark.parametrize("env_id", IDS)
def test_every_id_passes_gymnasiums_env_checker(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        # Unbounded Box observations (the card's scales keep them about in [-1, 1]).
        warnings.simplefilter("ignore", UserWarning)
        check_env(env.unwrapped)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.dtype == np.float32


def test_a_seed_is_a_scenario_and_episodes_replay_exactly():
    env = gym.make("skydrop/SmallGuidance-v0")
    o1, info = env.reset(seed=7_000_005)
    assert info["scenario_seed"] == 7_000_005 and o1.dtype == np.float32 and o1.shape == (11,)
    run1 = [env.step(a)[:4] for a in actions(40)]
    o2, _ = env.reset(seed=7_000_005)
    run2 = [env.step(a)[:4] for a in actions(40)]
    assert np.array_equal(o1, o2)
    for (a, b) in zip(run1, run2):
        assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
    o3, _ = env.reset(seed=7_000_006)
    assert not np.array_equal(o1, o3)
    # Without a seed: training scenarios from np_random, reproducible from the first seed.
    env.reset(seed=3)
    s1 = [env.reset()[1]["scenario_seed"] for _ in range(3)]
    env.reset(seed=3)
    s2 = [env.reset()[1]["scenario_seed"] for _ in range(3)]
    assert s1 == s2 and all(0 <= s < 7_000_000 for s in s1)


def test_episodes_end_terminated_or_truncated_with_the_outcome_and_the_physics_in_info():
    env = SkydropEnv("small", "aiming", reward="sparse")
    ok = 0
    for seed in range(7_000_000, 7_000_010):
        env.reset(seed=seed)
        for _ in range(2000):
            obs, r, term, trunc, info = env.step(env.expert_action())
            if term or trunc:
                break
        assert term != trunc
        if info["outcome"] == "success":
            ok += 1
            assert term and r == 1.0 and 0.0 <= info["release_error_m"] <= 10.0
        else:
            # The expert's aiming circles without capturing from some starts: a time limit.
            assert info["outcome"] == "timeout" and trunc and r == 0.0
        for k in ("d_los_m", "predicted_impact_error_m", "time_s", "n_m", "e_m", "h_m", "task"):
            assert k in info
    assert ok >= 8
    # A policy that never turns in guidance runs out of steps or area: an ending either way.
    env = SkydropEnv("small", "guidance")
    env.reset(seed=11)
    n = 0
    while True:
        _, _, term, trunc, info = env.step(np.array([0.0], dtype=np.float32))
        n += 1
        if term or trunc:
            break
    assert info["outcome"] in ("timeout", "out_of_area", "breach", "success")
    assert trunc == (info["outcome"] == "timeout") and n <= env._env.max_steps


def test_the_mission_env_flies_guidance_hand_over_aiming_and_the_real_impact():
    env = gym.make("skydrop/SmallMission-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=7_000_005)
    u = env.unwrapped
    assert obs.shape == (1 + 11 + 7,) and obs[0] == 0.0
    phases, handed = [], False
    while True:
        obs, r, term, trunc, info = env.step(u.expert_action())
        phases.append(obs[0])
        handed |= info.get("handed_over", False)
        if term or trunc:
            break
    assert handed and phases[-1] == 1.0 and phases[0] == 0.0
    assert info["success"] is True and info["outcome"] == "success"
    assert info["real_impact_error_m"] < 1.0  # the expert aims to ~0.1 m on small
    img = env.render()
    assert img.shape == (1000, 1400, 3) and img.dtype == np.uint8 and img.std() > 10


def test_the_native_vector_env_equals_single_envs_and_autoresets():
    n = 6
    venv = gym.make_vec("skydrop/SmallAiming-v0", num_envs=n, vectorization_mode="vector_entry_point")
    assert isinstance(venv.unwrapped, SkydropVectorEnv)
    obs, info = venv.reset(seed=100)
    singles = [SkydropEnv("small", "aiming") for _ in range(n)]
    sobs = [e.reset(seed=100 + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(obs, np.stack(sobs))
    ended = np.zeros(n, dtype=bool)
    restarted = 0
    for t in range(300):
        a = np.array([[0.5 * np.sin(0.1 * t + i)] for i in range(n)], dtype=np.float32)
        prev_ended = ended.copy()
        obs, rew, term, trunc, infos = venv.step(a)
        for i, e in enumerate(singles):
            if prev_ended[i]:
                restarted += 1
                assert rew[i] == 0.0 and not term[i] and not trunc[i]
                continue
            if e is None:
                continue
            o, r, te, tr, _ = e.step(a[i])
            assert np.array_equal(obs[i], o) and rew[i] == r and term[i] == te and trunc[i] == tr
            if te or tr:
                singles[i] = None
        ended = term | trunc
        if ended.any():
            assert infos["_outcome"][ended].all()
    assert restarted > 0, "some aiming episode ended and was reset"
    # SyncVectorEnv of the registered env works as well.
    sync = gym.vector.SyncVectorEnv([lambda: gym.make("skydrop/SmallGuidance-v0") for _ in range(3)])
    o, _ = sync.reset(seed=1)
    o2, r, te, tr, _ = sync.step(np.zeros((3, 1), dtype=np.float32))
    assert o.shape == (3, 11) and r.shape == (3,)


def test_a_link_env_over_a_lockstep_sitl_equals_the_offline_env(lockstep_sitl):
    off = SkydropEnv("small", "guidance")
    link = SkydropEnv("small", "guidance", link=lockstep_sitl)
    for seed in (3, 4242):
        assert np.array_equal(off.reset(seed=seed)[0], link.reset(seed=seed)[0])
        for a in actions(60):
            x, y = off.step(a), link.step(a)
            assert np.array_equal(x[0], y[0]) and x[1:4] == y[1:4]
            if x[2] or x[3]:
                break


def test_the_companions_settings_fly_as_skydrop_eval_flies_them(tmp_path, skydrop_bin):
    # Gusts over a 100 ms link: the expert's missions with the compensation and the live
    # impact predictor land where `skydrop eval` with the same flags says, and the predictor
    # changes the flight.
    sim = {"gust_std_m_s": 1.0, "latency_ms": 100.0}
    seeds = range(7_000_000, 7_000_006)

    def fly(**companion):
        env = SkydropEnv("small", "mission", sim=sim, **companion)
        out = []
        for seed in seeds:
            env.reset(seed=seed)
            while True:
                _, _, term, trunc, info = env.step(env.expert_action())
                if term or trunc:
                    break
            out.append(info.get("real_impact_error_m"))
        return out

    def evaluate(*flags):
        d = tmp_path / "-".join(flags)
        r = subprocess.run(
            [str(skydrop_bin), "eval", "--task", "mission", "--preset", "small", "--policy", "expert",
             "--episodes", str(len(seeds)), "--seed-base", str(seeds[0]), "--gust-std", "1",
             "--latency-ms", "100", "--out", str(d), *flags],
            capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        rows = list(csv.DictReader(open(d / "episodes.csv")))
        return [float(x["real_impact_error_m"]) if x["real_impact_error_m"] else None for x in rows]

    live = fly(link_latency_ms=100, impact_model="live")
    assert live == pytest.approx(evaluate("--link-latency-ms", "100", "--impact-model", "live"), abs=1e-9)
    # The envs' default is cached (as train's); eval's is live-mean (as fly's).
    cached = fly(link_latency_ms=100)
    assert cached == pytest.approx(evaluate("--link-latency-ms", "100", "--impact-model", "cached"), abs=1e-9)
    assert live != cached
    mean = fly(link_latency_ms=100, impact_model="live-mean")
    assert mean == pytest.approx(evaluate("--link-latency-ms", "100", "--impact-model", "live-mean"), abs=1e-9)
    assert mean == pytest.approx(evaluate("--link-latency-ms", "100"), abs=1e-9)
    estimated = fly(link_latency_ms=100, impact_model="estimated")
    assert estimated == pytest.approx(evaluate("--link-latency-ms", "100", "--impact-model", "estimated"), abs=1e-9)
    assert mean != live
    venv = SkydropVectorEnv(2, "small", "aiming", sim=sim, link_latency_ms=100, impact_model="live")
    obs, _ = venv.reset(seed=7_000_000)
    assert obs.shape == (2, 7)
    with pytest.raises(ValueError, match="impact_model"):
        SkydropEnv("small", "mission", impact_model="psychic")
    with pytest.raises(ValueError, match="link_latency_ms"):
        SkydropEnv("small", "guidance", link_latency_ms=-5)
    with pytest.raises(ValueError, match="link_latency_ms"):
        SkydropVectorEnv(1, "small", "guidance", link_latency_ms=float("nan"))


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="preset"):
        SkydropEnv("large", "guidance")
    with pytest.raises(ValueError, match="task"):
        SkydropEnv("small", "landing")
    with pytest.raises(ValueError, match="windspeed"):
        SkydropEnv("small", "guidance", sim={"windspeed": 3})
    with pytest.raises(ValueError, match="obs_spec"):
        SkydropEnv("small", "guidance", obs_spec="eq11")
    with pytest.raises(ValueError, match="reward"):
        SkydropEnv("small", "guidance", reward="dense")
    env = SkydropEnv("small", "guidance")
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(1, dtype=np.float32))
    env.reset(seed=1)
    with pytest.raises(ValueError, match="one value"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="32-bit"):
        env.reset(seed=2**40)
    with pytest.raises(RuntimeError):
        SkydropEnv("small", "guidance", link="udpout:127.0.0.1:9").reset(seed=1)


def read_safetensors(path):
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        lo, hi = meta["data_offsets"]
        assert meta["dtype"] == "F32"
        out[name] = np.frombuffer(raw[8 + n + lo:8 + n + hi], dtype="<f4").reshape(meta["shape"])
    return out


def test_an_exported_actor_is_what_skydrop_eval_flies(tmp_path, skydrop_bin):
    # The shipped small guidance actor, read as plain arrays and exported again from Python:
    # `skydrop eval` must fly the copy exactly as it flies the original.
    root = skydrop_bin.parents[2]
    original = root / "models" / "small-guidance.safetensors"
    t = read_safetensors(original)
    layers = [(t[f"actor.l{i}.weight"], t[f"actor.l{i}.bias"]) for i in range(len(t) // 2)]
    copy = tmp_path / "py-guidance.safetensors"
    card = skydrop.export(layers, copy, preset="small", task="guidance", obs_spec="eq10",
                          training={"library": "numpy", "note": "a copy of the shipped actor"})
    assert json.load(open(card))["actor_layers"] == [11, 64, 128, 128, 1]

    def evaluate(model):
        out = subprocess.run(
            [str(skydrop_bin), "eval", "--task", "guidance", "--preset", "small", "--model", str(model),
             "--episodes", "20", "--seed-base", "7000000", "--json", str(tmp_path / "e.json")],
            capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        e = json.load(open(tmp_path / "e.json"))
        return e["success_rate"], e["flight_time_s"]

    assert evaluate(copy) == evaluate(original)
    # The wrong shapes never reach the disk.
    with pytest.raises(ValueError, match="inputs"):
        skydrop.export(layers, tmp_path / "bad.safetensors", preset="small", task="aiming")
    assert not (tmp_path / "bad.safetensors").exists()
    with pytest.raises(ValueError, match="outputs"):
        skydrop.export(layers[:-1], tmp_path / "bad.safetensors", preset="small", task="guidance")


def test_a_shipped_model_flies_from_python_as_in_skydrop(skydrop_bin):
    root = skydrop_bin.parents[2]
    pol = skydrop.Policy(str(root / "models" / "small-aiming.safetensors"))
    assert pol.obs_spec == "eq11+impact+fine"
    env = SkydropEnv("small", "aiming", obs_spec=pol.obs_spec)
    ok = 0
    for seed in range(7_000_000, 7_000_020):
        obs, _ = env.reset(seed=seed)
        while True:
            obs, r, term, trunc, info = env.step(pol(obs))
            if term or trunc:
                break
        ok += info["outcome"] == "success"
    card = json.loads(pol.card_json)
    # The card's own evaluation says 0.99+ on 1000 seeds: 20 should almost all succeed.
    assert card["task"] == "aiming" and ok >= 18, ok


def test_relu_actors_as_stable_baselines3_builds_them_fly_in_skydrop(tmp_path, skydrop_bin):
    rng = np.random.default_rng(0)
    sizes = [11, 32, 16, 1]
    layers = [(rng.normal(0, 0.3, (o, i)).astype(np.float32), rng.normal(0, 0.1, o).astype(np.float32))
              for i, o in zip(sizes[:-1], sizes[1:])]
    path = tmp_path / "relu-guidance.safetensors"
    skydrop.export(layers, path, preset="small", task="guidance", activation="relu")
    assert json.load(open(path.with_suffix(".json")))["activation"] == "relu"
    pol = skydrop.Policy(str(path))
    obs = rng.normal(0, 0.5, 11).astype(np.float32)
    x = obs.astype(np.float64)
    for i, (w, b) in enumerate(layers):
        x = w.astype(np.float64) @ x + b
        x = np.tanh(x) if i == len(layers) - 1 else np.maximum(x, 0.0)
    assert abs(float(pol(obs)[0]) - x[0]) < 1e-5
    out = subprocess.run(
        [str(skydrop_bin), "eval", "--task", "guidance", "--preset", "small", "--model", str(path),
         "--episodes", "2", "--seed-base", "7000000"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    with pytest.raises(ValueError, match="activation"):
        skydrop.export(layers, tmp_path / "x-guidance.safetensors", preset="small", task="guidance",
                       activation="gelu")


def test_payload_fall_is_the_sitls_ballistic_model():
    # A level release from 150 m at 22 m/s in still air: the drag-free fall takes
    # sqrt(2 h / g) = 5.53 s and goes 121.7 m; drag makes it slower and shorter.
    n, e, t = skydrop.payload_fall("small", (0.0, 0.0, -150.0), (22.0, 0.0, 0.0))
    assert e == 0.0
    assert 0.8 * 121.7 < n < 121.7 and 5.53 < t < 6.5
    # Home's altitude AMSL thins the air: a little longer.
    n_high, _, _ = skydrop.payload_fall("small", (0.0, 0.0, -150.0), (22.0, 0.0, 0.0),
                                        home_alt_amsl_m=584.0)
    assert n < n_high < 121.7
    # A 5 m/s wind towards the east drifts it east, but less than the air moves in the fall:
    # it leaves with the ground velocity, and drag only slowly gives it the air's.
    _, e_wind, _ = skydrop.payload_fall("small", (0.0, 0.0, -150.0), (22.0, 0.0, 0.0), (0.0, 5.0))
    assert 1.0 < e_wind < 0.5 * 5.0 * t
    # A release sinking at 2 m/s falls sooner.
    _, _, t_sink = skydrop.payload_fall("small", (0.0, 0.0, -150.0), (22.0, 0.0, 2.0))
    assert t_sink < t
    # On the ground already: lands where it is.
    assert skydrop.payload_fall("small", (3.0, 4.0, 0.0), (22.0, 0.0, 0.0)) == (3.0, 4.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        skydrop.payload_fall("small", (0.0, 0.0, float("nan")), (22.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        skydrop.payload_fall("huge", (0.0, 0.0, -150.0), (22.0, 0.0, 0.0))
