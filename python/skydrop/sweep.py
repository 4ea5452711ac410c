"""Sweeps of `skydrop train` / `skydrop eval` / `skydrop envelope` runs: a TOML spec crossed
into runs, each run one `skydrop` process, on a Ray cluster or sequentially, the results merged
into ``DIR/results.csv`` and ``DIR/results.md``::

    python -m skydrop.sweep SPEC.toml --out DIR [--address auto|ray://HOST:PORT] [--local]

The spec (README "Sweeps"; ``scripts/ablation.toml`` is a full one)::

    [sweep]
    command = "train"          # train (default) | eval | envelope: the command of each run
    threads = 1                # cores per run: Ray's num_cpus, and the run's --threads
    retries = 3                # a failed or lost run is tried again this many times
    name = "{task}-{reward}-s{seed}"   # run directory name (str.format over the run's flags)

    [base]                     # flags of the command for every run (long names, - or _)
    preset = "small"
    env = "offline"
    hp = "fast"
    episodes = 300

    [axes]                     # crossed: one run per combination
    task = ["aiming", "guidance"]
    reward = ["sparse", "base", "advice"]

    seeds = [1, 2, 3]          # the innermost axis, `seed`

    [[rule]]                   # flags set on the runs that match
    when = { reward = "sparse" }
    set = { episodes = 400 }

    [[grid]]                   # more runs: its own base (over the top one), axes and seeds
    base = { preset = "paper" }
    axes = { task = ["aiming"], reward = ["base"] }
    seeds = [1]

    [eval]                     # after each train run: skydrop eval of its actor
    episodes = 1000
    seed_base = 7000000

    [envelope]                 # after each train run: skydrop envelope of its actor
    episodes = 100

Every run is deterministic (the same flags give the same files), finished runs are skipped, an
interrupted train run continues with ``--resume`` from its last checkpoint, so the sweep is
resumable and idempotent and ``results.csv`` is the same byte for byte whether the runs went to
a cluster, to a local Ray (``ray.init()``) or one after another without Ray (``--local``).
Wall-clock figures go to ``timings.csv`` (and a table of results.md) only.
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import fcntl
import io
import itertools
import json
import os
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass, field

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

COMMANDS = ("train", "eval", "envelope")

# The flags of each command (DESIGN "Commands and files" and `skydrop CMD --help`); the binary's
# own --help adds any newer ones.
KNOWN_FLAGS = {
    "train": {"task", "preset", "reward", "env", "hp", "seed", "episodes", "total_steps",
              "max_wall_s", "config", "init", "checkpoint_every", "num_envs"},
    "eval": {"task", "preset", "model", "guidance_model", "aiming_model", "policy", "episodes",
             "seed_base", "env", "wind", "wind_speed", "eta_turn", "gust_std", "latency_ms",
             "release_lead_ms", "tangent_margin", "gust_fall"},
    "envelope": {"preset", "episodes", "seed_base", "grid", "policies", "model",
                 "guidance_model", "aiming_model", "gust_fall"},
}
# Flags the sweep sets itself.
MANAGED = {
    "train": {"out", "resume", "threads", "help"},
    "eval": {"json", "out", "threads", "help"},
    "envelope": {"out", "threads", "help"},
}
# Flags whose values are files: relative paths are relative to the spec's folder.
PATH_FLAGS = {"config", "init", "model", "guidance_model", "aiming_model", "grid", "mission"}
CHOICES = {
    "task": ("guidance", "aiming", "mission"),
    "preset": ("paper", "small"),
    "reward": ("sparse", "base", "advice"),
    "hp": ("paper", "fast"),
    "policy": ("model", "expert", "tangent"),
    "gust_fall": ("held", "evolving"),
}
INTS = {"seed", "episodes", "total_steps", "checkpoint_every", "num_envs", "seed_base"}
NUMBERS = {"max_wall_s", "eta_turn", "gust_std", "latency_ms", "release_lead_ms",
           "tangent_margin"}
TRAIN_NEEDS = ("task", "preset", "reward", "env", "hp", "seed")


class SpecError(ValueError):
    """A bad spec: the message names the field."""


class RunFailed(RuntimeError):
    """A run's process failed or was killed: worth another attempt (it resumes)."""


class RunRejected(RuntimeError):
    """The command refused its flags (exit 2): another attempt would fail the same way."""


@dataclass
class Run:
    name: str
    axes: dict  # the values that vary, in axis order
    flags: dict  # every flag of the command (base, axes, rules)


@dataclass
class Spec:
    path: str
    command: str
    threads: int
    retries: int
    axis_keys: list
    runs: list
    eval: dict | None = None
    envelope: dict | None = None
    warnings: list = field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# The spec


def _key(k, where):
    if not isinstance(k, str) or not re.fullmatch(r"[a-z][a-z0-9_-]*", k):
        raise SpecError(f"{where}: `{k}` is not a flag name (lower-case letters, digits, - or _)")
    return k.replace("-", "_")


def _scalar(v, where):
    if isinstance(v, bool) or isinstance(v, (int, float, str)):
        return v
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                         for x in v):
        return tuple(v)  # e.g. wind = [5.66, 5.66] -> --wind 5.66,5.66
    raise SpecError(f"{where}: expected a string, a number, true/false or a list of numbers, "
                    f"got {v!r}")


def _table(t, where):
    if t is None:
        return {}
    if not isinstance(t, dict):
        raise SpecError(f"{where}: expected a table")
    return {_key(k, f"{where}.{k}"): _scalar(v, f"{where}.{k}") for k, v in t.items()}


def _axes(t, where):
    if t is None:
        return {}
    if not isinstance(t, dict):
        raise SpecError(f"{where}: expected a table of lists")
    out = {}
    for k, v in t.items():
        kk = _key(k, f"{where}.{k}")
        if not isinstance(v, list) or not v:
            raise SpecError(f"{where}.{k}: expected a non-empty list of values")
        vals = [_scalar(x, f"{where}.{k}[{i}]") for i, x in enumerate(v)]
        if len(set(map(repr, vals))) != len(vals):
            raise SpecError(f"{where}.{k}: a value is listed twice")
        out[kk] = vals
    return out


def _seeds(v, where):
    if v is None:
        return None
    if (not isinstance(v, list) or not v
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in v)):
        raise SpecError(f"{where}: expected a non-empty list of non-negative integers")
    if len(set(v)) != len(v):
        raise SpecError(f"{where}: a seed is listed twice")
    return list(v)


def _check_flag(cmd, k, v, where, known, base_dir, warnings):
    if k in MANAGED[cmd]:
        raise SpecError(f"{where}: `{k}` is set by the sweep itself (the run directory, "
                        f"--resume and the threads come from [sweep] and --out)")
    if k not in known:
        raise SpecError(f"{where}: `skydrop {cmd}` has no flag --{k.replace('_', '-')}")
    if k in CHOICES and v not in CHOICES[k]:
        raise SpecError(f"{where}: {v!r} is not one of {', '.join(CHOICES[k])}")
    if k in INTS and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
        raise SpecError(f"{where}: expected a non-negative integer, got {v!r}")
    if k in NUMBERS and (not isinstance(v, (int, float)) or isinstance(v, bool)):
        raise SpecError(f"{where}: expected a number, got {v!r}")
    if k == "env" and not (v == "offline" or (isinstance(v, str) and v.startswith("link:"))):
        raise SpecError(f"{where}: expected offline or link:CONN, got {v!r}")
    if k in PATH_FLAGS:
        if not isinstance(v, str):
            raise SpecError(f"{where}: expected a path, got {v!r}")
        p = v if os.path.isabs(v) else os.path.join(base_dir, v)
        if not os.path.exists(p):
            raise SpecError(f"{where}: {p} does not exist (relative paths are relative to the "
                            f"spec's folder)")
        return os.path.abspath(p)
    if k == "max_wall_s" and v:
        warnings.append(f"{where}: a wall-clock cap makes the run's length depend on the "
                        f"machine; results.csv is then not reproducible (use episodes or "
                        f"total_steps)")
    return v


def _flag_text(v):
    if isinstance(v, tuple):
        return ",".join(_num(x) for x in v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return _num(v)
    return str(v)


def _num(x):
    return str(x) if isinstance(x, int) else repr(float(x))


def argv_of(flags):
    """`--flag value` pairs in the flags' order."""
    out = []
    for k, v in flags.items():
        out += [f"--{k.replace('_', '-')}", _flag_text(v)]
    return out


def _safe(s):
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", s)


def _name(template, flags, axes, where):
    if template is None:
        if not axes:
            return "run"
        return "__".join(f"{k}={_safe(_flag_text(v))}" for k, v in axes.items())
    try:
        n = template.format(**{k: _flag_text(v) for k, v in flags.items()})
    except (KeyError, IndexError, ValueError) as e:
        raise SpecError(f"{where}: cannot fill {template!r} from the run's flags ({e!r}); "
                        f"names are formatted from the flags, e.g. \"{{task}}-s{{seed}}\"")
    if not n or n in (".", "..") or _safe(n) != n:
        raise SpecError(f"{where}: {n!r} is not a usable directory name")
    return n


def help_flags(binary, cmd):
    """The long flags `skydrop CMD --help` lists (empty if the binary is not there)."""
    if not binary:
        return set()
    try:
        out = subprocess.run([binary, cmd, "--help"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return set()
    return {m.replace("-", "_") for m in re.findall(r"^\s+(?:-\w, )?--([a-z0-9-]+)", out.stdout,
                                                      re.M)}


def load_spec(path, binary=None):
    """Parses and checks a spec; every problem is a SpecError naming its field."""
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except OSError as e:
        raise SpecError(f"{path}: cannot read it ({e.strerror})")
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML ({e})")
    base_dir = os.path.dirname(os.path.abspath(path))
    unknown = set(raw) - {"sweep", "base", "axes", "seeds", "grid", "rule", "eval", "envelope"}
    if unknown:
        raise SpecError(f"{path}: unknown top-level field(s) {', '.join(sorted(unknown))} "
                        f"(sweep, base, axes, seeds, grid, rule, eval, envelope)")
    sw = raw.get("sweep", {})
    if not isinstance(sw, dict):
        raise SpecError("sweep: expected a table")
    bad = set(sw) - {"command", "threads", "retries", "name"}
    if bad:
        raise SpecError(f"sweep.{sorted(bad)[0]}: unknown field (command, threads, retries, name)")
    cmd = sw.get("command", "train")
    if cmd not in COMMANDS:
        raise SpecError(f"sweep.command: {cmd!r} is not one of {', '.join(COMMANDS)}")
    threads = sw.get("threads", 1)
    if not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= 256:
        raise SpecError(f"sweep.threads: expected an integer 1..256, got {threads!r}")
    retries = sw.get("retries", 3)
    if not isinstance(retries, int) or isinstance(retries, bool) or not 0 <= retries <= 100:
        raise SpecError(f"sweep.retries: expected an integer 0..100, got {retries!r}")
    template = sw.get("name")
    if template is not None and not isinstance(template, str):
        raise SpecError("sweep.name: expected a string such as \"{task}-s{seed}\"")
    known = {c: KNOWN_FLAGS[c] | (help_flags(binary, c) - MANAGED[c]) for c in COMMANDS}
    warnings = []

    top_base = _table(raw.get("base"), "base")
    grids = []
    if "axes" in raw or "seeds" in raw or "grid" not in raw:
        grids.append(("", {}, _axes(raw.get("axes"), "axes"), _seeds(raw.get("seeds"), "seeds")))
    g = raw.get("grid", [])
    if not isinstance(g, list):
        raise SpecError("grid: expected [[grid]] tables")
    for i, t in enumerate(g):
        w = f"grid[{i}]"
        if not isinstance(t, dict):
            raise SpecError(f"{w}: expected a table")
        bad = set(t) - {"base", "axes", "seeds"}
        if bad:
            raise SpecError(f"{w}.{sorted(bad)[0]}: unknown field (base, axes, seeds)")
        grids.append((w + ".", _table(t.get("base"), f"{w}.base"), _axes(t.get("axes"), f"{w}.axes"),
                      _seeds(t.get("seeds"), f"{w}.seeds")))
    rules = []
    r = raw.get("rule", [])
    if not isinstance(r, list):
        raise SpecError("rule: expected [[rule]] tables")
    for i, t in enumerate(r):
        w = f"rule[{i}]"
        if not isinstance(t, dict) or set(t) - {"when", "set"} or "set" not in t:
            raise SpecError(f"{w}: expected a table with `when` (optional) and `set`")
        when = {}
        for k, v in (t.get("when") or {}).items():
            kk = _key(k, f"{w}.when.{k}")
            alts = v if isinstance(v, list) else [v]
            when[kk] = [_scalar(x, f"{w}.when.{k}") for x in alts]
        rules.append((w, when, _table(t.get("set"), f"{w}.set")))

    follow = {}
    for sec in ("eval", "envelope"):
        if sec in raw:
            if cmd != "train":
                raise SpecError(f"{sec}: a follow-up {sec} is for train sweeps (sweep.command = "
                                f"\"train\"); for a {cmd} sweep put its flags in [base]/[axes]")
            t = _table(raw[sec], sec)
            follow[sec] = {k: _check_flag(sec, k, v, f"{sec}.{k}", known[sec], base_dir, warnings)
                           for k, v in t.items()}
    if cmd == "train" and "eval" in follow:
        ev = follow["eval"]
        if "model" in ev or "policy" in ev:
            raise SpecError("eval.model: the follow-up eval flies the run's own actor; "
                            "--model and --policy are set by the sweep")

    runs, axis_keys, names, used_rules = [], [], {}, set()
    for prefix, gbase, axes, seeds in grids:
        seeds_at = f"{prefix}seeds"
        if "seeds" in axes:  # `seeds = [...]` written under [axes]
            seeds_at = f"{prefix}axes.seeds"
            if seeds is not None:
                raise SpecError(f"{seeds_at}: give the seeds once")
            seeds = _seeds(axes.pop("seeds"), seeds_at)
        if seeds is not None:
            if cmd != "train":
                raise SpecError(f"{seeds_at}: seeds are training seeds (sweep.command = "
                                f"\"train\"); an eval sweep crosses seed_base in [axes]")
            if "seed" in axes:
                raise SpecError(f"{prefix}axes.seed: give the seeds once, as `seeds`")
            axes = {**axes, "seed": seeds}
        for k in axes:
            if k not in axis_keys:
                axis_keys.append(k)
        keys = list(axes)
        for combo in itertools.product(*(axes[k] for k in keys)):
            av = dict(zip(keys, combo))
            flags = {**top_base, **gbase, **av}
            origin = {**{k: f"base.{k}" for k in top_base},
                      **{k: f"{prefix}base.{k}" for k in gbase},
                      **{k: f"{prefix}axes.{k}" for k in av}}
            for w, when, st in rules:
                if all(k in flags and any(flags[k] == x for x in xs) for k, xs in when.items()):
                    flags.update(st)
                    origin.update({k: f"{w}.set.{k}" for k in st})
                    used_rules.add(w)
            flags = {k: _check_flag(cmd, k, v, origin[k], known[cmd], base_dir, warnings)
                     for k, v in flags.items()}
            nm = _name(template, flags, av, "sweep.name")
            if cmd == "train" and "config" not in flags:
                for need in TRAIN_NEEDS:
                    if need not in flags:
                        raise SpecError(f"base.{need}: run {nm} has no `{need}` (give it in "
                                        f"[base], [axes], `seeds` or a rule, or a `config` file)")
            if cmd == "train" and flags.get("task") == "mission":
                raise SpecError(f"{origin['task']}: train tasks are guidance and aiming")
            if nm in names:
                raise SpecError(f"sweep.name: two runs are both named {nm!r} ({names[nm]} and "
                                f"{av}); give sweep.name a pattern over every axis")
            names[nm] = av
            runs.append(Run(nm, av, flags))
    if not runs:
        raise SpecError(f"{path}: the spec makes no runs")
    for w, _, _ in rules:
        if w not in used_rules:
            raise SpecError(f"{w}.when: matches no run (a misspelt flag or value?)")
    return Spec(os.path.abspath(path), cmd, threads, retries, axis_keys, runs,
                follow.get("eval"), follow.get("envelope"), list(dict.fromkeys(warnings)))


# ---------------------------------------------------------------------------------------------
# One run (in a Ray task or in this process)

def _die_with_parent():
    """In the child: SIGKILL it when the worker that started it dies (a lost task must not
    leave a process writing its run directory beside the retry)."""
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _run(argv, log, env, lock_fd):
    log.write(f"$ {' '.join(argv)}\n")
    log.flush()
    p = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                       preexec_fn=_die_with_parent, pass_fds=(lock_fd,))
    if p.returncode == 2:
        raise RunRejected(f"`{' '.join(argv[:2])}` refused its flags (exit 2); see {log.name}")
    if p.returncode != 0:
        how = (f"killed by signal {-p.returncode}" if p.returncode < 0
               else f"exit {p.returncode}")
        raise RunFailed(f"`{' '.join(argv[:2])}` failed ({how}); see {log.name}")


def _has_checkpoint(d):
    try:
        return any(n.startswith("ep") for n in os.listdir(os.path.join(d, "checkpoints")))
    except OSError:
        return False


def _json_ok(p):
    try:
        with open(p) as f:
            json.load(f)
        return True
    except (OSError, ValueError):
        return False


def trained(d):
    return os.path.isfile(os.path.join(d, "actor.safetensors")) and _json_ok(
        os.path.join(d, "actor.json"))


def complete(job, d):
    """Whether run directory `d` holds every result `job` asks for."""
    env_done = os.path.isfile(os.path.join(d, "envelope", "envelope.csv"))
    eval_done = _json_ok(os.path.join(d, "eval.json"))
    if job["command"] == "train":
        return (trained(d) and (job["eval"] is None or eval_done)
                and (job["envelope"] is None or env_done))
    return eval_done if job["command"] == "eval" else env_done


def _card(d):
    with open(os.path.join(d, "actor.json")) as f:
        return json.load(f)


def _eval_models(task_of_run, actor, ev):
    if ev.get("task", task_of_run) != "mission":
        return {"model": actor}
    other = "aiming" if task_of_run == "guidance" else "guidance"
    if f"{other}_model" not in ev:
        raise RunRejected(f"eval.{other}_model: an eval with task mission of a {task_of_run} "
                          f"run needs the {other} model to fly with")
    return {f"{task_of_run}_model": actor}


def _atomic_dir(final, make):
    """Runs `make(tmp)` into final + '.part', then renames it: a killed step leaves no
    half-written result that looks finished."""
    tmp = final + ".part"
    shutil.rmtree(tmp, ignore_errors=True)
    make(tmp)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)


def execute(job):
    """One run: its train (new, resumed or skipped), then its eval / envelope, each skipped
    when its result is already there. Returns what the driver records about this attempt."""
    t0 = time.time()
    work = job["work"]
    d = os.path.join(work, job["name"])
    os.makedirs(os.path.join(work, ".sweep"), exist_ok=True)
    os.makedirs(os.path.join(work, "logs"), exist_ok=True)
    threads = str(job["threads"])
    env = None  # the children inherit this environment
    binary, cmd, flags = job["binary"], job["command"], job["flags"]
    steps = []
    lock_path = os.path.join(work, ".sweep", job["name"] + ".lock")
    lock_fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        # One process per run directory: a retry waits here until a lost attempt's child is gone.
        fcntl.flock(lock_fd, fcntl.LOCK_EX)
        with open(os.path.join(work, "logs", job["name"] + ".log"), "a") as log:
            log.write(f"# attempt on {socket.gethostname()} pid {os.getpid()} at "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n")

            def run(*argv):
                _run([binary, *argv], log, env, lock_fd)

            def eval_step(fl):
                if _json_ok(os.path.join(d, "eval.json")):
                    steps.append("eval skipped")
                    return

                def make(tmp):
                    os.makedirs(tmp)
                    run("eval", *argv_of(fl), "--threads", threads, "--json",
                        os.path.join(tmp, "eval.json"), "--out", tmp)
                _atomic_dir(os.path.join(d, "eval"), make)
                os.replace(os.path.join(d, "eval", "eval.json"), os.path.join(d, "eval.json"))
                steps.append("eval")

            def envelope_step(fl):
                if os.path.isfile(os.path.join(d, "envelope", "envelope.csv")):
                    steps.append("envelope skipped")
                    return
                _atomic_dir(os.path.join(d, "envelope"), lambda tmp: run(
                    "envelope", *argv_of(fl), "--threads", threads, "--out", tmp))
                steps.append("envelope")

            if cmd == "train":
                tflag = ["--threads", threads] if job["train_threads"] else []
                if trained(d):
                    steps.append("train skipped (finished)")
                elif _has_checkpoint(d):
                    budget = {k: flags[k] for k in ("episodes", "total_steps", "max_wall_s")
                              if k in flags}
                    run("train", "--resume", d, *argv_of(budget), *tflag)
                    steps.append("train resumed")
                else:
                    shutil.rmtree(d, ignore_errors=True)
                    run("train", *argv_of(flags), *tflag, "--out", d)
                    steps.append("train")
                if not trained(d):
                    raise RunFailed(f"train of {job['name']} exited 0 without actor.safetensors "
                                    f"and actor.json")
                card = _card(d)
                actor = os.path.join(d, "actor.safetensors")
                if job.get("eval") is not None:
                    ev = job["eval"]
                    eval_step({"task": card["task"], "preset": card["preset"],
                               **_eval_models(card["task"], actor, ev), **ev})
                if job.get("envelope") is not None:
                    envelope_step({"preset": card["preset"], f"{card['task']}_model": actor,
                                   **job["envelope"]})
            else:
                os.makedirs(d, exist_ok=True)
                (eval_step if cmd == "eval" else envelope_step)(flags)
            log.write(f"# done: {', '.join(steps)} in {time.time() - t0:.1f} s\n")
    finally:
        os.close(lock_fd)
    res = {"name": job["name"], "steps": steps, "wall_s": time.time() - t0,
           "host": socket.gethostname()}
    if job.get("copy_back"):
        res["tar"] = _pack(d)
    return res


def _pack(d):
    """The run directory without its checkpoints, as a tar (copy-back mode)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(d, arcname=os.path.basename(d),
              filter=lambda i: None if "/checkpoints" in i.name else i)
    return buf.getvalue()


def _unpack(data, out):
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as t:
        for m in t.getmembers():
            if m.name.startswith("/") or ".." in m.name.split("/") or not (m.isfile() or m.isdir()):
                raise RunFailed(f"copy-back: unexpected member {m.name!r}")
        t.extractall(out)


# ---------------------------------------------------------------------------------------------
# Results

def first_reach(rows, level):
    """(episode, env steps, wall_s) of the first metrics row whose success(100) >= level once the
    last 100 episodes are all learner episodes (the warm-up never counts), else None."""
    start = next((int(r["episode"]) for r in rows if r["losses/qf1_loss"]), None)
    if start is None:
        return None
    for r in rows:
        if int(r["episode"]) >= start + 100 and float(r["charts/success_rate_100"]) >= level:
            return int(r["episode"]), int(r["global_step"]), float(r["wall_s"])
    return None


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _learned_envelope(d):
    with open(os.path.join(d, "envelope", "envelope.csv")) as f:
        rows = [r for r in csv.DictReader(f) if r["policy"] == "learned"]
    if not rows:
        return {}
    sr = [float(r["success_rate"]) for r in rows]
    imp = [float(r["real_impact_median_m"]) for r in rows if r["real_impact_median_m"]]
    return {"envelope_cells": len(rows), "envelope_min_success": min(sr),
            "envelope_mean_success": round(statistics.fmean(sr), 6),
            "envelope_max_impact_median_m": max(imp) if imp else None}


def result_rows(spec, out):
    """(header, rows of results.csv, timing rows): from the runs' files only, so the same runs
    give the same table wherever they ran."""
    rows, timings = [], []
    for run in spec.runs:
        d = os.path.join(out, run.name)
        r = {"run": run.name}
        for k in spec.axis_keys:
            r[k] = _flag_text(run.axes[k]) if k in run.axes else ""
        t = {"run": run.name}
        if spec.command == "train":
            with open(os.path.join(d, "metrics.csv")) as f:
                m = list(csv.DictReader(f))
            card = _card(d)
            tr = card.get("training", {})
            last = m[-1] if m else {}
            r90, r95 = first_reach(m, 0.9), first_reach(m, 0.95)
            r.update({
                "task": card.get("task"), "preset": card.get("preset"),
                "episodes": last.get("episode"), "env_steps": last.get("global_step"),
                "updates": tr.get("updates"),
                "final_success_100": last.get("charts/success_rate_100"),
                "episodes_to_90": r90 and r90[0], "env_steps_to_90": r90 and r90[1],
                "episodes_to_95": r95 and r95[0], "env_steps_to_95": r95 and r95[1],
                "hit_wall_cap": str(bool(tr.get("hit_wall_cap", False))).lower(),
            })
            wall = float(last["wall_s"]) if last else None
            upd = tr.get("updates")
            t.update({"train_wall_s": wall, "wall_s_to_90": r90 and r90[2],
                      "wall_s_to_95": r95 and r95[2],
                      "updates_per_s": round(upd / wall, 1) if upd and wall else None})
        if spec.command == "eval" or (spec.command == "train" and spec.eval is not None):
            with open(os.path.join(d, "eval.json")) as f:
                ev = json.load(f)
            fails = ev.get("failures") or {}
            r.update({
                "eval_task": ev.get("task"), "eval_policy": ev.get("policy"),
                "eval_episodes": ev.get("episodes"), "eval_seed_base": ev.get("seed_base"),
                "success_rate": ev.get("success_rate"),
                "success_ci95_lo": (ev.get("success_ci95") or [None, None])[0],
                "success_ci95_hi": (ev.get("success_ci95") or [None, None])[1],
                "failures": ";".join(f"{k}={v}" for k, v in sorted(fails.items()) if v),
                "flight_time_median_s": (ev.get("flight_time_s") or {}).get("median"),
                "predicted_impact_error_median_m":
                    (ev.get("predicted_impact_error_m") or {}).get("median"),
                "real_impact_error_median_m":
                    (ev.get("real_impact_error_m") or {}).get("median"),
            })
        if spec.command == "envelope" or (spec.command == "train" and spec.envelope is not None):
            r.update(_learned_envelope(d))
        rows.append(r)
        timings.append(t)
    header = []
    for r in rows:
        for k in r:
            if k not in header:
                header.append(k)
    return header, rows, timings


def write_csv(path, header, rows):
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for r in rows:
            w.writerow([_fmt(r.get(k)) for k in header])
    os.replace(tmp, path)


def _md_table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        out.append("| " + " | ".join(_md_cell(r.get(k)) for k in header) + " |")
    return "\n".join(out)


def _md_cell(v):
    if v is None or v == "":
        return "-"
    if isinstance(v, str) and re.fullmatch(r"-?\d+\.\d+(e-?\d+)?", v):
        v = float(v)
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v).replace("|", "\\|")


def markdown(spec, header, rows, timings, footer):
    """results.md: the runs, the mean over seeds of each configuration, and the wall clock."""
    parts = [f"# Sweep {os.path.basename(spec.path)}: {len(rows)} runs of `skydrop "
             f"{spec.command}`", "", "## Runs", "", _md_table(header, rows)]
    if "seed" in spec.axis_keys and len(rows) > 1:
        keys = [k for k in spec.axis_keys if k != "seed"]
        groups = {}
        for r in rows:
            groups.setdefault(tuple(r.get(k, "") for k in keys), []).append(r)
        agg = []
        for g, rs in groups.items():
            a = dict(zip(keys, g))
            a["seeds"] = len(rs)
            if "success_rate" in header:
                sr = [float(r["success_rate"]) for r in rs]
                a["mean Monte Carlo success (min-max)"] = (
                    f"{statistics.fmean(sr):.3f} ({min(sr):.3f}-{max(sr):.3f})")
            if "episodes_to_90" in header:
                for lv in ("90", "95"):
                    reach = [r for r in rs if r.get(f"episodes_to_{lv}")]
                    a[f"runs reaching {lv} %"] = f"{len(reach)}/{len(rs)}"
                    a[f"mean episodes to {lv} %"] = (
                        f"{statistics.fmean(int(r[f'episodes_to_{lv}']) for r in reach):.0f}"
                        if reach else "-")
                    a[f"mean env steps to {lv} %"] = (
                        f"{statistics.fmean(int(r[f'env_steps_to_{lv}']) for r in reach):.0f}"
                        if reach else "-")
            agg.append(a)
        ah = list(agg[0]) if agg else []
        parts += ["", "## Per configuration (over seeds)", "", _md_table(ah, agg)]
    if any(len(t) > 1 for t in timings):
        th = [k for k in timings[0]]
        parts += ["", "## Wall clock (the machine these runs trained on; not reproducible)", "",
                  _md_table(th, timings)]
    parts += ["", footer, ""]
    return "\n".join(parts)


# ---------------------------------------------------------------------------------------------
# The driver

def find_binary(given):
    for c in (given, os.environ.get("SKYDROP")):
        if c:
            if not (os.path.isfile(c) and os.access(c, os.X_OK)):
                raise SpecError(f"skydrop binary {c} is not an executable file")
            return os.path.abspath(c)
    w = shutil.which("skydrop")
    if w:
        return w
    local = os.path.join(os.getcwd(), "target", "release", "skydrop")
    if os.path.isfile(local):
        return local
    raise SpecError("no skydrop binary: give --binary, set SKYDROP, put skydrop on PATH or run "
                    "from a checkout with target/release/skydrop")


def _jobs(spec, work, binary, copy_back):
    train_threads = "threads" in help_flags(binary, "train")
    for run in spec.runs:
        yield run, {"name": run.name, "work": work, "binary": binary, "command": spec.command,
                    "flags": run.flags, "threads": spec.threads, "train_threads": train_threads,
                    "eval": spec.eval, "envelope": spec.envelope, "copy_back": copy_back}


def _only(spec, only):
    """Keeps the runs whose flags match every KEY=VALUE of --only."""
    for o in only:
        if "=" not in o:
            raise SpecError(f"--only {o}: expected KEY=VALUE")
        k, v = o.split("=", 1)
        k = k.replace("-", "_")
        spec.runs = [r for r in spec.runs if k in r.flags and _flag_text(r.flags[k]) == v]
    if not spec.runs:
        raise SpecError(f"--only {' '.join(only)}: no run of the spec matches")


def _reachable(address):
    """HOST:PORT and ray://HOST:PORT answer a TCP connect within 10 s (Ray itself keeps
    retrying an address that does not answer for minutes)."""
    hp = address[len("ray://"):] if address.startswith("ray://") else address
    if hp == "auto" or ":" not in hp:
        return
    host, port = hp.rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except (OSError, ValueError) as e:
        raise ConnectionError(f"nothing answers at {hp} ({e})") from None


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m skydrop.sweep",
        description="Cross a TOML sweep spec into skydrop train / eval / envelope runs, run them "
                    "on Ray (or one after another with --local) and merge the results into "
                    "DIR/results.csv and DIR/results.md.")
    ap.add_argument("spec", metavar="SPEC.toml")
    ap.add_argument("--out", required=True, metavar="DIR",
                    help="the sweep's directory: one run directory per run, logs/, results.*")
    ap.add_argument("--address", help="Ray cluster to join: auto (the running one) or "
                    "ray://HOST:PORT; default: RAY_ADDRESS if set, else a local Ray")
    ap.add_argument("--local", action="store_true",
                    help="no Ray: run the runs one after another in this process")
    ap.add_argument("--num-cpus", type=int, help="CPUs of a local Ray (default: all)")
    ap.add_argument("--binary", help="the skydrop binary (default: $SKYDROP, skydrop on PATH, "
                    "then ./target/release/skydrop); on a cluster the same path on every node")
    ap.add_argument("--copy-back", action="store_true",
                    help="DIR is not on storage the nodes share: each run works in a node-local "
                    "folder and its directory (without checkpoints) is copied back into DIR")
    ap.add_argument("--only", action="append", default=[], metavar="KEY=VALUE",
                    help="run only the runs with this flag value (repeatable)")
    ap.add_argument("--dry-run", action="store_true", help="list the runs and exit")
    a = ap.parse_args(argv)
    if a.local and a.address:
        ap.error("--local and --address exclude each other")
    try:
        binary = find_binary(a.binary)
        spec = load_spec(a.spec, binary)
        _only(spec, a.only)
    except SpecError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for w in spec.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if a.dry_run:
        for r in spec.runs:
            print(f"{r.name}: skydrop {spec.command} {' '.join(argv_of(r.flags))}")
        return 0
    out = os.path.abspath(a.out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        print(f"error: --out {a.out}: cannot make the directory ({e.strerror})", file=sys.stderr)
        return 2
    work = out
    if a.copy_back:
        work = os.path.join(os.path.expanduser("~"), ".cache", "skydrop-sweep",
                            re.sub(r"[^A-Za-z0-9]", "_", out).strip("_"))
    t0 = time.time()
    done, failed = {}, {}
    jobs = list(_jobs(spec, work, binary, a.copy_back))
    n = len(jobs)

    def record(res):
        if res.get("tar") is not None:
            shutil.rmtree(os.path.join(out, res["name"]), ignore_errors=True)
            _unpack(res.pop("tar"), out)
        done[res["name"]] = res
        print(f"[{len(done) + len(failed)}/{n}] {res['name']}: {', '.join(res['steps'])} "
              f"({res['wall_s']:.1f} s, {res['host']})", file=sys.stderr, flush=True)

    def fail(name, e):
        failed[name] = e
        print(f"[{len(done) + len(failed)}/{n}] {name}: FAILED: {e}", file=sys.stderr, flush=True)

    todo = []
    for run, job in jobs:
        if complete(job, os.path.join(out, run.name)):
            record({"name": run.name, "steps": ["finished before"], "wall_s": 0.0,
                    "host": socket.gethostname()})
        else:
            todo.append((run, job))
    jobs = todo
    if not jobs:
        mode = "nothing to run"
    elif a.local:
        mode = "sequential (--local)"
        for run, job in jobs:
            for attempt in range(spec.retries + 1):
                try:
                    record(execute(job))
                    break
                except RunFailed as e:
                    if attempt == spec.retries:
                        fail(run.name, e)
                    else:
                        print(f"{run.name}: {e}; attempt {attempt + 2}", file=sys.stderr)
                except (RunRejected, OSError, ValueError, KeyError) as e:
                    fail(run.name, e)
                    break
    else:
        try:
            import ray
        except ImportError:
            print("error: Ray is not installed (pip install 'ray>=2.9'), or run with --local",
                  file=sys.stderr)
            return 2
        try:
            if a.address:
                _reachable(a.address)
                ray.init(address=a.address, log_to_driver=False)
            elif os.environ.get("RAY_ADDRESS"):
                ray.init(log_to_driver=False)
            else:
                ray.init(num_cpus=a.num_cpus, include_dashboard=False, log_to_driver=False)
        except Exception as e:  # Ray raises ConnectionError, RuntimeError, ValueError ...
            where = a.address or os.environ.get("RAY_ADDRESS") or "a local Ray"
            print(f"error: cannot start or reach Ray ({where}): {e}", file=sys.stderr)
            return 3
        cpus = int(ray.cluster_resources().get("CPU", 0))
        mode = f"Ray ({cpus} CPUs)"
        task = ray.remote(execute).options(num_cpus=spec.threads, max_retries=spec.retries,
                                           retry_exceptions=[RunFailed])
        pending = {task.remote(job): run.name for run, job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                name = pending.pop(ref)
                try:
                    record(ray.get(ref))
                except Exception as e:  # a task's error, after its retries
                    cause = getattr(e, "cause", None) or e
                    fail(name, cause)
    wall = time.time() - t0
    finished = [r for r in spec.runs if r.name in done]
    if finished:
        keep = spec.runs
        spec.runs = finished
        header, rows, timings = result_rows(spec, out)
        spec.runs = keep
        write_csv(os.path.join(out, "results.csv"), header, rows)
        write_csv(os.path.join(out, "timings.csv"), list(timings[0]), timings)
        footer = (f"{len(finished)} of {n} runs; this sweep took {wall:.0f} s, {mode}, "
                  f"{spec.threads} thread(s) per run.")
        with open(os.path.join(out, "results.md.tmp"), "w") as f:
            f.write(markdown(spec, header, rows, timings, footer))
        os.replace(os.path.join(out, "results.md.tmp"), os.path.join(out, "results.md"))
    print(f"sweep: {len(done)} of {n} runs finished in {wall:.1f} s ({mode}); "
          f"wrote {os.path.join(out, 'results.csv')}", file=sys.stderr)
    if failed:
        for k, e in failed.items():
            print(f"sweep: {k} failed: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    # Run from the importable module, so that Ray's workers find `execute` and `RunFailed`.
    from skydrop.sweep import main as _main

    try:
        sys.exit(_main())
    except BrokenPipeError:  # e.g. --dry-run | head
        sys.exit(0)
