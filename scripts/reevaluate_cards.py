#!/usr/bin/env python3
"""Re-runs every evaluation a model card records (each entry whose `command` is a
`skydrop eval ... --json EVAL.json`, as scripts/ship_model.py wrote it) with the binary and
defaults of now, and writes the fresh eval.json into the card in its place, the command kept
(standard library only; run from the repository root, after `cargo build --release`):

  python3 scripts/reevaluate_cards.py models/*.json [--dry-run]

Then `python3 scripts/model_tables.py` regenerates the README and EXPERIMENTS tables. Entries
whose figures changed are listed (success, and the median real impact error of missions)."""
import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile


def entries(node, path=""):
    """Yields (parent, key, entry, path) for every dict holding an eval command."""
    if isinstance(node, dict):
        for k, v in node.items():
            p = f"{path}.{k}" if path else k
            if isinstance(v, dict) and " eval " in str(v.get("command", "")) \
                    and "EVAL.json" in str(v.get("command", "")):
                yield node, k, v, p
            else:
                yield from entries(v, p)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from entries(v, f"{path}[{i}]")


def rerun(command):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "eval.json")
        argv = [out if a == "EVAL.json" else a for a in shlex.split(command)]
        r = subprocess.run(argv, capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{command} failed ({r.returncode}):\n{r.stderr}")
        with open(out) as f:
            ev = json.load(f)
    ev["command"] = command
    return ev


def brief(ev):
    s = f"{ev['success_rate']:.3f}"
    real = (ev.get("real_impact_error_m") or {}).get("median")
    if real is not None:
        s += f" real {real:.2f} m"
    return s


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cards", nargs="+")
    ap.add_argument("--dry-run", action="store_true", help="list the commands, run nothing")
    a = ap.parse_args()
    for card in a.cards:
        with open(card) as f:
            c = json.load(f)
        found = list(entries(c))
        print(f"{card}: {len(found)} evaluations", flush=True)
        for parent, key, old, path in found:
            if a.dry_run:
                print(f"  {path}: {old['command']}")
                continue
            new = rerun(old["command"])
            mark = "" if brief(new) == brief(old) else "   (was " + brief(old) + ")"
            print(f"  {path}: {brief(new)}{mark}", flush=True)
            parent[key] = new
        if not a.dry_run:
            tmp = card + ".tmp"
            with open(tmp, "w") as f:
                json.dump(c, f, indent=2)
                f.write("\n")
            os.replace(tmp, card)


if __name__ == "__main__":
    main()
