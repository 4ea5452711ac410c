#!/usr/bin/env python3
"""Ships a trained actor as models/<preset>-<task>.safetensors + .json and writes its
evaluation into the card (standard library only; needs target/release/skydrop).

  python3 scripts/ship_model.py --preset small --task guidance --actor RUN/actors/epN.safetensors \
      --note "why this one" [--eta 0.74]
  python3 scripts/ship_model.py --preset small --mission [--eta 0.74]   # after both tasks

The card's `evaluation` is `skydrop eval --episodes 1000 --seed-base 7000000 --json` of the
shipped file (docs/design.md); `evaluation_eta_turn` holds the same at other eta_turn values,
`expert_evaluation` the expert on the same seeds, `evaluation_wind` the same in a constant
wind (--wind N,E), `mission_evaluation` full missions of the shipped pair (wind off, then each
--wind); with --teacher tangent also the tangent guide (`--policy tangent`) on the same seeds."""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

BIN = os.environ.get("SKYDROP", "target/release/skydrop")
EPISODES, SEED_BASE = 1000, 7_000_000


def evaluate(task, preset, model=None, eta=None, wind=None, expert=False, guidance=None, aiming=None,
             policy=None, margin=None):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "eval.json")
        cmd = [BIN, "eval", "--task", task, "--preset", preset, "--episodes", str(EPISODES),
               "--seed-base", str(SEED_BASE), "--json", out]
        if policy:
            cmd += ["--policy", policy]
            if margin is not None:
                cmd += ["--tangent-margin", str(margin)]
        elif expert:
            cmd += ["--policy", "expert"]
        elif guidance:
            cmd += ["--guidance-model", guidance, "--aiming-model", aiming]
        elif model:
            cmd += ["--model", model]
        if eta is not None:
            cmd += ["--eta-turn", str(eta)]
        if wind is not None:
            cmd += ["--wind", wind]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr}")
        with open(out) as f:
            ev = json.load(f)
        ev["command"] = " ".join(c if c != out else "EVAL.json" for c in cmd)
        return ev


def summary(ev):
    s = f"{ev['success_rate']:.3f} {ev['failures']} flight {ev['flight_time_s']['median']} s"
    if "real_impact_error_m" in ev:
        s += f" real impact {ev['real_impact_error_m']['median']:.2f} m"
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", required=True, choices=["paper", "small"])
    ap.add_argument("--task", choices=["guidance", "aiming"])
    ap.add_argument("--actor")
    ap.add_argument("--note", default="")
    ap.add_argument("--config", help="the training configuration kept in the repository")
    ap.add_argument("--reproduce", action="append", default=[],
                    help="a command that reproduces the model (repeatable, in order)")
    ap.add_argument("--reproduce-model", help="the file those commands produce")
    ap.add_argument("--eta", type=float, action="append", default=[])
    ap.add_argument("--wind", action="append", default=[],
                    help="also evaluate in this wind N,E m/s (at eta_turn 1.0 and each --eta)")
    ap.add_argument("--mission", action="store_true")
    ap.add_argument("--teacher", choices=["tangent"],
                    help="also evaluate this hand-written teacher on the same seeds "
                         "(teacher_evaluation, teacher_evaluation_wind; missions: teacher_by_eta_turn)")
    ap.add_argument("--teacher-margin", type=float, help="its --tangent-margin (turn radii)")
    a = ap.parse_args()
    if a.mission:
        g = f"models/{a.preset}-guidance.safetensors"
        m = f"models/{a.preset}-aiming.safetensors"
        res = {"1.0": evaluate("mission", a.preset, guidance=g, aiming=m)}
        exp = {"1.0": evaluate("mission", a.preset, expert=True)}
        for eta in a.eta:
            res[str(eta)] = evaluate("mission", a.preset, guidance=g, aiming=m, eta=eta)
            exp[str(eta)] = evaluate("mission", a.preset, expert=True, eta=eta)
        for w in a.wind:
            for eta in [None] + a.eta:
                k = f"wind {w}" + ("" if eta is None else f", eta_turn {eta}")
                res[k] = evaluate("mission", a.preset, guidance=g, aiming=m, eta=eta, wind=w)
                exp[k] = evaluate("mission", a.preset, expert=True, eta=eta, wind=w)
        tea = {}
        if a.teacher:
            tea["1.0"] = evaluate("mission", a.preset, policy=a.teacher, margin=a.teacher_margin)
            for w in a.wind:
                tea[f"wind {w}"] = evaluate("mission", a.preset, policy=a.teacher, margin=a.teacher_margin, wind=w)
        for k in res:
            print(f"mission {k}: learned {summary(res[k])} | expert {summary(exp[k])}")
        for k in tea:
            print(f"mission {k}: {a.teacher} {summary(tea[k])}")
        for path in (g, m):
            card_path = path[: -len(".safetensors")] + ".json"
            with open(card_path) as f:
                card = json.load(f)
            card["mission_evaluation"] = {"learned_by_eta_turn": res, "expert_by_eta_turn": exp}
            if tea:
                card["mission_evaluation"]["teacher"] = a.teacher
                card["mission_evaluation"]["teacher_by_eta_turn"] = tea
            with open(card_path, "w") as f:
                json.dump(card, f, indent=2)
                f.write("\n")
        return
    if not (a.task and a.actor):
        sys.exit("--task and --actor are needed (or --mission)")
    src_card = a.actor[: -len(".safetensors")] + ".json"
    with open(src_card) as f:
        card = json.load(f)
    if card["task"] != a.task or card["preset"] != a.preset:
        sys.exit(f"{src_card} is a {card['preset']} {card['task']} model")
    os.makedirs("models", exist_ok=True)
    dst = f"models/{a.preset}-{a.task}.safetensors"
    shutil.copyfile(a.actor, dst)
    card["training"]["source"] = a.actor
    if a.note:
        card["training"]["selection"] = a.note
    if a.config:
        card["training"]["config"] = a.config
    if a.reproduce:
        card["training"]["reproduce"] = {"commands": a.reproduce, "model": a.reproduce_model}
    for k in ("evaluation", "expert_evaluation", "evaluation_eta_turn", "expert_evaluation_eta_turn",
              "evaluation_wind", "expert_evaluation_wind", "mission_evaluation",
              "teacher_evaluation", "teacher_evaluation_wind"):
        card.pop(k, None)
    write_card(dst, card)
    card["evaluation"] = evaluate(a.task, a.preset, model=dst)
    card["expert_evaluation"] = evaluate(a.task, a.preset, expert=True)
    print(f"{dst}: {summary(card['evaluation'])} | expert {summary(card['expert_evaluation'])}")
    if a.teacher:
        card["teacher_evaluation"] = evaluate(a.task, a.preset, policy=a.teacher, margin=a.teacher_margin)
        print(f"  {a.teacher}: {summary(card['teacher_evaluation'])}")
        for w in a.wind:
            card.setdefault("teacher_evaluation_wind", {})
            card["teacher_evaluation_wind"][f"wind {w}"] = evaluate(
                a.task, a.preset, policy=a.teacher, margin=a.teacher_margin, wind=w)
    if a.eta:
        card["evaluation_eta_turn"] = {}
        card["expert_evaluation_eta_turn"] = {}
        for eta in a.eta:
            card["evaluation_eta_turn"][str(eta)] = evaluate(a.task, a.preset, model=dst, eta=eta)
            card["expert_evaluation_eta_turn"][str(eta)] = evaluate(a.task, a.preset, expert=True, eta=eta)
            print(f"  eta {eta}: {summary(card['evaluation_eta_turn'][str(eta)])} | expert "
                  f"{summary(card['expert_evaluation_eta_turn'][str(eta)])}")
    for w in a.wind:
        card.setdefault("evaluation_wind", {})
        card.setdefault("expert_evaluation_wind", {})
        for eta in [None] + a.eta:
            k = f"wind {w}" + ("" if eta is None else f", eta_turn {eta}")
            card["evaluation_wind"][k] = evaluate(a.task, a.preset, model=dst, eta=eta, wind=w)
            card["expert_evaluation_wind"][k] = evaluate(a.task, a.preset, expert=True, eta=eta, wind=w)
            print(f"  {k}: {summary(card['evaluation_wind'][k])} | expert "
                  f"{summary(card['expert_evaluation_wind'][k])}")
    write_card(dst, card)


def write_card(model, card):
    with open(model[: -len(".safetensors")] + ".json", "w") as f:
        json.dump(card, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main()
