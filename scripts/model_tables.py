#!/usr/bin/env python3
"""Regenerates the learned-vs-expert tables of README.md ("Shipped models") and EXPERIMENTS.md
(section 1) from the model cards in models/ (their `evaluation`, `expert_evaluation`,
`*_eta_turn`, `*_wind` and `mission_evaluation` keys, written by scripts/ship_model.py).
Standard library only; run from the repository root:  python3 scripts/model_tables.py"""
import json
import re

def ci(e): return f"[{e['success_ci95'][0]:.3f}, {e['success_ci95'][1]:.3f}]"
def fails(e):
    f=e['failures']; return ", ".join(f"{v} {k.replace('_',' ')}" for k,v in f.items()) or "-"
def ft(e): return e['flight_time_s']['median']
def row(task,cond,L,E,full):
    imp="-"
    if task=='aiming':
        p=L['predicted_impact_error_m']; q=E['predicted_impact_error_m']
        if p['median'] is not None: imp=f"predicted {p['median']:.2f} ({p['p90']:.2f}) / {q['median']:.2f} ({q['p90']:.2f}) m" if full else f"predicted {p['median']:.2f} / {q['median']:.2f} m"
    if task=='mission':
        imp=f"real {L['real_impact_error_m']['median']:.2f} / {E['real_impact_error_m']['median']:.2f} m"
    if full:
        return f"| {task} | {cond} | **{L['success_rate']:.3f}** {ci(L)} | {fails(L)} | {E['success_rate']:.3f} {ci(E)} | {fails(E)} | {ft(L):.2f} / {ft(E):.2f} s | {imp} |"
    return f"| {task} | {cond} | {L['success_rate']:.3f} {ci(L)} | {E['success_rate']:.3f} | {ft(L):.2f} / {ft(E):.2f} s | {imp} |"

def table_rows(preset, full):
    out = []
    for task in ['guidance','aiming']:
        try: c=json.load(open(f'models/{preset}-{task}.json'))
        except OSError: continue
        out.append(row(task,'eta 1.0',c['evaluation'],c['expert_evaluation'],full))
        for k,v in c.get('evaluation_eta_turn',{}).items(): out.append(row(task,f'eta {k}',v,c['expert_evaluation_eta_turn'][k],full))
        for k,v in c.get('evaluation_wind',{}).items(): out.append(row(task,k,v,c['expert_evaluation_wind'][k],full))
    c=json.load(open(f'models/{preset}-guidance.json'))
    m=c['mission_evaluation']
    for k,v in m['learned_by_eta_turn'].items():
        cond = 'eta 1.0' if k=='1.0' else (f'eta {k}' if not k.startswith('wind') else k)
        out.append(row('mission',cond,v,m['expert_by_eta_turn'][k],full))
    return [r.replace('eta_turn 0.74', 'eta 0.74') for r in out]


def teacher_rows(preset):
    """Rows for the hand-written teacher on the same seeds, if the guidance card has them."""
    c = json.load(open(f'models/{preset}-guidance.json'))
    if 'teacher_evaluation' not in c:
        return []
    m = c['mission_evaluation']
    pairs = [('guidance', 'eta 1.0', c['teacher_evaluation'], c['evaluation'], c['expert_evaluation'])]
    for k, v in c.get('teacher_evaluation_wind', {}).items():
        pairs.append(('guidance', k, v, c['evaluation_wind'][k], c['expert_evaluation_wind'][k]))
    for k, v in m.get('teacher_by_eta_turn', {}).items():
        pairs.append(('mission', 'eta 1.0' if k == '1.0' else k, v, m['learned_by_eta_turn'][k],
                      m['expert_by_eta_turn'][k]))
    out = ["| task | conditions | tangent guide success [95 % CI] | median flight time tangent / learned / expert |",
           "|---|---|---|---|"]
    for task, cond, t, l, e in pairs:
        out.append(f"| {task} | {cond} | {t['success_rate']:.3f} {ci(t)} | {ft(t):.2f} / {ft(l):.2f} / {ft(e):.2f} s |")
    return out


def replace_marked(s, name, new):
    a, b = f"<!-- {name} -->\n", f"<!-- /{name} -->"
    if a not in s:
        return s
    i = s.index(a) + len(a)
    return s[:i] + "\n" + "\n".join(new) + "\n\n" + s[s.index(b, i):]


def replace_block(s, header, new):
    i = s.index(header)
    j = s.index("\n| guidance |", i) + 1
    lines = s[j:].split("\n")
    n = 0
    while n < len(lines) and re.match(r"\| (guidance|aiming|mission) \|", lines[n]):
        n += 1
    end = j + len("\n".join(lines[:n]))
    return s[:j] + "\n".join(new) + s[end:]


def main():
    r = open("README.md").read()
    r = replace_block(r, "\n`small`\n", table_rows("small", False))
    r = replace_block(r, "\n`paper`\n", table_rows("paper", False))
    r = replace_marked(r, "paper-teacher", teacher_rows("paper"))
    r = replace_marked(r, "small-teacher", teacher_rows("small"))
    open("README.md", "w").write(r)
    e = open("EXPERIMENTS.md").read()
    e = replace_block(e, "### small, Monte Carlo, 1000 episodes", table_rows("small", True))
    e = replace_block(e, "### paper, Monte Carlo, 1000 episodes", table_rows("paper", True))
    e = replace_marked(e, "paper-teacher", teacher_rows("paper"))
    e = replace_marked(e, "small-teacher", teacher_rows("small"))
    open("EXPERIMENTS.md", "w").write(e)


if __name__ == "__main__":
    main()
