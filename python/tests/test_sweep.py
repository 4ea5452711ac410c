"""`python -m skydrop.sweep`: a sweep on a local Ray cluster equals its sequential run byte for
byte, a task whose worker is killed mid-run is retried by Ray and resumes from its checkpoint,
a finished sweep re-runs nothing, and a bad spec is a clear error naming the field."""

import csv
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import pytest

from skydrop import sweep

# Tiny networks (tests/train.rs's fixture): a run of a few hundred steps learns for real, in
# well under a second per 30 episodes.
TINY = (pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "tiny_train.toml"
        ).read_text().replace("checkpoint_every = 2", "checkpoint_every = 5")
assert "checkpoint_every = 5" in TINY

SPEC = """
[sweep]
name = "{reward}-s{seed}"
retries = 2

[base]
config = "tiny.toml"
episodes = EPISODES

[axes]
reward = ["base", "advice"]
seeds = [1, 2]

[eval]
episodes = 20
seed_base = 7000000
"""


def write_spec(tmp_path, episodes=30, text=SPEC):
    (tmp_path / "tiny.toml").write_text(TINY)
    p = tmp_path / "spec.toml"
    p.write_text(text.replace("EPISODES", str(episodes)))
    return p


def run_sweep(spec, out, *extra, env=None, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "skydrop.sweep", str(spec), "--out", str(out), *extra],
        capture_output=True, text=True, timeout=timeout, env=env)


def ok(p):
    assert p.returncode == 0, f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}"


def files_of(out, names):
    """Every result of the runs that must not depend on where they ran: the actors and episode
    tables byte for byte, eval.json but the actor's path, metrics.csv but its timing columns."""
    got = {}
    for n in names:
        d = out / n
        got[n + "/actor.safetensors"] = (d / "actor.safetensors").read_bytes()
        ev = json.loads((d / "eval.json").read_text())
        ev.pop("model")  # the path of the actor, in this sweep's directory
        got[n + "/eval.json"] = ev
        got[n + "/episodes.csv"] = (d / "eval" / "episodes.csv").read_bytes()
        with open(d / "metrics.csv") as f:
            got[n + "/metrics"] = [
                {k: v for k, v in r.items() if k not in ("charts/SPS", "wall_s")}
                for r in csv.DictReader(f)]
    return got


NAMES = ["base-s1", "base-s2", "advice-s1", "advice-s2"]


def test_a_sweep_on_local_ray_equals_its_sequential_run_and_reruns_nothing(tmp_path,
                                                                          skydrop_bin):
    spec = write_spec(tmp_path)
    env = {**os.environ, "SKYDROP": str(skydrop_bin)}
    ok(run_sweep(spec, tmp_path / "seq", "--local", env=env))
    ok(run_sweep(spec, tmp_path / "ray", "--num-cpus", "2", env=env))
    seq = (tmp_path / "seq" / "results.csv").read_bytes()
    assert seq == (tmp_path / "ray" / "results.csv").read_bytes()
    assert files_of(tmp_path / "seq", NAMES) == files_of(tmp_path / "ray", NAMES)
    rows = list(csv.DictReader(open(tmp_path / "seq" / "results.csv")))
    assert [r["run"] for r in rows] == NAMES
    assert [r["reward"] for r in rows] == ["base", "base", "advice", "advice"]
    assert all(r["episodes"] == "30" and r["eval_episodes"] == "20" for r in rows)
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in rows)
    md = (tmp_path / "seq" / "results.md").read_text()
    assert "| base-s1 |" in md and "## Per configuration (over seeds)" in md
    # Idempotent: a finished sweep runs nothing again and writes the same results.
    p = run_sweep(spec, tmp_path / "seq", "--local", env=env)
    ok(p)
    assert p.stderr.count("finished before") == 4, p.stderr
    assert (tmp_path / "seq" / "results.csv").read_bytes() == seq
    # Copied back from node-local work folders (DIR not shared): the same results.
    home = tmp_path / "home"
    home.mkdir()
    ok(run_sweep(spec, tmp_path / "copy", "--num-cpus", "2", "--copy-back",
                 env={**env, "HOME": str(home)}))
    assert (tmp_path / "copy" / "results.csv").read_bytes() == seq
    assert not (tmp_path / "copy" / "base-s1" / "checkpoints").exists()
    assert (home / ".cache" / "skydrop-sweep").is_dir()


def _train_pid(run_dir):
    """The pid of the `skydrop train` process writing run_dir, or None."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"train" in cmd and str(run_dir).encode() in cmd:
            return int(pid)
    return None


def _parent(pid):
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def test_a_task_whose_worker_is_killed_is_retried_by_ray_and_resumes(tmp_path, skydrop_bin):
    spec = write_spec(tmp_path, episodes=250, text=SPEC.replace(
        'reward = ["base", "advice"]\nseeds = [1, 2]', 'reward = ["base"]\nseeds = [1]'))
    env = {**os.environ, "SKYDROP": str(skydrop_bin)}
    out = tmp_path / "ray"
    run = out / "base-s1"
    p = subprocess.Popen(
        [sys.executable, "-m", "skydrop.sweep", str(spec), "--out", str(out), "--num-cpus", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        t = time.time()
        while not (sweep._has_checkpoint(run) and _train_pid(run)):
            assert time.time() - t < 120, "no checkpoint appeared"
            assert p.poll() is None, p.communicate()
            time.sleep(0.02)
        time.sleep(0.2)
        train = _train_pid(run)
        worker = _parent(train)
        assert worker != p.pid, "the run must be in a Ray worker, not in the driver"
        os.kill(worker, signal.SIGKILL)  # the node's worker is lost mid-run
        stdout, stderr = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stderr
    log = (out / "logs" / "base-s1.log").read_text()
    assert log.count("# attempt on") == 2, log
    assert "--resume" in log, log
    assert "train resumed" in stderr, stderr
    # Only the steps since the checkpoint were lost: the result is the uninterrupted run's.
    ok(run_sweep(spec, tmp_path / "seq", "--local", env=env))
    assert (out / "results.csv").read_bytes() == (tmp_path / "seq" / "results.csv").read_bytes()
    assert files_of(out, ["base-s1"]) == files_of(tmp_path / "seq", ["base-s1"])


def test_eval_and_envelope_sweeps(tmp_path, skydrop_bin):
    models = pathlib.Path(__file__).resolve().parents[2] / "models"
    spec = tmp_path / "ev.toml"
    spec.write_text(f"""
[sweep]
command = "eval"
[base]
task = "aiming"
preset = "small"
episodes = 10
[axes]
policy = ["expert", "model"]
seed_base = [7000000, 7000010]
[[rule]]
when = {{ policy = "model" }}
set = {{ model = "{models}/small-aiming.safetensors" }}
""")
    env = {**os.environ, "SKYDROP": str(skydrop_bin)}
    ok(run_sweep(spec, tmp_path / "ev", "--local", env=env))
    rows = list(csv.DictReader(open(tmp_path / "ev" / "results.csv")))
    assert [(r["policy"], r["seed_base"]) for r in rows] == [
        ("expert", "7000000"), ("expert", "7000010"), ("model", "7000000"), ("model", "7000010")]
    assert all(r["eval_episodes"] == "10" for r in rows)
    grid = tmp_path / "grid.toml"
    grid.write_text("wind_speed_m_s = [0.0]\nwind_from_deg = [0.0]\ngust_std_m_s = [0.0]\n"
                    "latency_ms = [0.0]\neta_turn = [1.0]\n")
    spec = tmp_path / "env.toml"
    spec.write_text("""
[sweep]
command = "envelope"
[base]
preset = "small"
grid = "grid.toml"
episodes = 4
policies = "learned"
[axes]
seed_base = [7000000, 7000004]
""")
    ok(run_sweep(spec, tmp_path / "env", "--local", env=env))
    rows = list(csv.DictReader(open(tmp_path / "env" / "results.csv")))
    assert [r["envelope_cells"] for r in rows] == ["1", "1"]
    assert (tmp_path / "env" / "seed_base=7000000" / "envelope" / "envelope.png").is_file()


@pytest.mark.parametrize("text, field", [
    ("[base]\npreset = 'small'\n[axes]\nreward = 'base'\n", "axes.reward"),
    ("[sweep]\ncommand = 'fly'\n", "sweep.command"),
    ("[sweep]\nthreads = 0\n", "sweep.threads"),
    ("[sweep]\nretry = 1\n", "sweep.retry"),
    ("[base]\ntask = 'aiming'\npreset = 'small'\nreward = 'bogus'\nenv = 'offline'\nhp = 'fast'\n"
     "seed = 1\n", "base.reward"),
    ("[base]\ntask = 'aiming'\npreset = 'small'\nenv = 'offline'\nhp = 'fast'\nseed = 1\n",
     "base.reward"),
    ("seeds = [1]\n[base]\ntask = 'aiming'\npreset = 'small'\nenv = 'offline'\nhp = 'fast'\n"
     "reward = 'base'\n[axes]\nwindd = [1]\n", "axes.windd"),
    ("[base]\nconfig = 'missing.toml'\n", "base.config"),
    ("[base]\nconfig = 'tiny.toml'\nout = 'x'\n", "base.out"),
    ("[base]\nconfig = 'tiny.toml'\nepisodes = -3\n", "base.episodes"),
    ("[base]\nconfig = 'tiny.toml'\n[axes]\nreward = ['base', 'advice']\n"
     "[[rule]]\nwhen = { reward = 'sparse' }\nset = { episodes = 5 }\n", "rule[0].when"),
    ("[sweep]\nname = 'same'\n[base]\nconfig = 'tiny.toml'\n[axes]\nseeds = [1, 2]\n",
     "sweep.name"),
    ("[sweep]\nname = '{rewad}'\n[base]\nconfig = 'tiny.toml'\n", "sweep.name"),
    ("[base]\nconfig = 'tiny.toml'\n[eval]\nepisodes = 'many'\n", "eval.episodes"),
    ("[sweep]\ncommand = 'eval'\n[axes]\nseeds = [1]\n", "axes.seeds"),
    ("[base\n", "not valid TOML"),
    ("[[grid]]\naxes = { reward = ['base'] }\nseed = [1]\n", "grid[0].seed"),
    ("[sweep]\ncommand = 'envelope'\n[base]\npreset = 'small'\ngust_fall = 'sideways'\n",
     "base.gust_fall"),
])
def test_a_bad_spec_is_a_clear_error_naming_the_field(tmp_path, skydrop_bin, text, field):
    (tmp_path / "tiny.toml").write_text(TINY)
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    with pytest.raises(sweep.SpecError, match=field.replace("[", r"\[").replace("]", r"\]")):
        sweep.load_spec(str(spec), str(skydrop_bin))
    # The command line says it and exits 2, running nothing.
    p = run_sweep(spec, tmp_path / "out", "--local", env={**os.environ,
                                                           "SKYDROP": str(skydrop_bin)})
    assert p.returncode == 2
    assert p.stderr.startswith("error: ") and field in p.stderr, p.stderr
    assert not (tmp_path / "out").exists()


def test_axes_rules_and_grids_expand_in_order(tmp_path, skydrop_bin):
    (tmp_path / "tiny.toml").write_text(TINY)
    spec = tmp_path / "s.toml"
    spec.write_text("""
[sweep]
name = "{preset}-{task}-{reward}-{hp}-s{seed}"
[base]
preset = "small"
env = "offline"
episodes = 300
[axes]
task = ["aiming", "guidance"]
hp = ["fast", "paper"]
reward = ["base"]
seeds = [1, 2]
[[rule]]
when = { hp = "paper" }
set = { episodes = 3000, total_steps = 600000 }
[[grid]]
base = { preset = "paper", episodes = 100 }
axes = { task = ["aiming"], hp = ["fast"], reward = ["sparse", "advice"] }
seeds = [1]
""")
    s = sweep.load_spec(str(spec), str(skydrop_bin))
    names = [r.name for r in s.runs]
    assert names[:4] == ["small-aiming-base-fast-s1", "small-aiming-base-fast-s2",
                         "small-aiming-base-paper-s1", "small-aiming-base-paper-s2"]
    assert names[8:] == ["paper-aiming-sparse-fast-s1", "paper-aiming-advice-fast-s1"]
    by = {r.name: r for r in s.runs}
    assert by["small-guidance-base-paper-s2"].flags["episodes"] == 3000
    assert by["small-guidance-base-paper-s2"].flags["total_steps"] == 600000
    assert by["small-guidance-base-fast-s2"].flags["episodes"] == 300
    assert "total_steps" not in by["small-guidance-base-fast-s2"].flags
    assert by["paper-aiming-advice-fast-s1"].flags["episodes"] == 100
    assert sweep.argv_of(by["paper-aiming-advice-fast-s1"].flags) == [
        "--preset", "paper", "--env", "offline", "--episodes", "100", "--task", "aiming",
        "--hp", "fast", "--reward", "advice", "--seed", "1"]
    assert s.axis_keys == ["task", "hp", "reward", "seed"]


def test_a_failing_run_is_exit_1_and_the_others_are_tabled(tmp_path, skydrop_bin):
    (tmp_path / "tiny.toml").write_text(TINY)
    spec = tmp_path / "fail.toml"
    # Run "run6" trains over a link where nothing answers (port 9, discard).
    spec.write_text("""
[sweep]
retries = 0
name = "run{checkpoint_every}"
[base]
config = "tiny.toml"
episodes = 5
[axes]
checkpoint_every = [5, 6]
[[rule]]
when = { checkpoint_every = 6 }
set = { env = "link:udpout:127.0.0.1:9" }
""")
    env = {**os.environ, "SKYDROP": str(skydrop_bin)}
    p = run_sweep(spec, tmp_path / "out", "--local", env=env)
    assert p.returncode == 1, p.stderr
    assert "run6 failed" in p.stderr and "logs/run6.log" in p.stderr, p.stderr
    rows = list(csv.DictReader(open(tmp_path / "out" / "results.csv")))
    assert [r["run"] for r in rows] == ["run5"]
    assert "stopped answering" in (tmp_path / "out" / "logs" / "run6.log").read_text()
    # Ray that cannot be reached: exit 3, with the address.
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    p = run_sweep(spec, tmp_path / "out2", "--address", f"127.0.0.1:{port}", env=env)
    assert p.returncode == 3 and f"127.0.0.1:{port}" in p.stderr, p.stderr


def test_an_unusable_out_or_missing_spec_is_exit_2(tmp_path, skydrop_bin):
    spec = write_spec(tmp_path)
    env = {**os.environ, "SKYDROP": str(skydrop_bin)}
    afile = tmp_path / "a-file"
    afile.write_text("")
    p = run_sweep(spec, afile, "--local", env=env)
    assert p.returncode == 2 and "--out" in p.stderr, p.stderr
    p = run_sweep(tmp_path / "missing.toml", tmp_path / "o", "--local", env=env)
    assert p.returncode == 2 and "cannot read it" in p.stderr, p.stderr
