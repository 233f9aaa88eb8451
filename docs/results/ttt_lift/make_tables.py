"""The tables of docs/results/ttt_lift/README.md from the scene files: python docs/results/ttt_lift/make_tables.py [OUT/ttt_ablations]

always against never per family, auto (the ttt.trigger=auto run, checked against the decisions measured alone
and the always run), online."""
import json, sys
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from worldagen_rl.ttt.report import by_family, summarize, paired_success
from worldagen_rl.acting.metrics import wilson_interval, markdown_table

F = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent / "test" / "ttt_ablations")
scenes = [json.loads(p.read_text())["result"] for p in sorted((F / "baseline/ttt/scenes").glob("*.json"))]
order = ["light", "table_color", "noise", "layout", "mass"]
fam = by_family(scenes)

def rate(k, n):
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} = {100*k/n:.1f}% [{100*lo:.1f}, {100*hi:.1f}]"

def exact(pair):  # the online row's p-values, to two significant digits (the other tables print three)
    return f"{pair['p']:.2g}"

def change(summary, key="world_model_loss"):  # a summary's relative change of a held-out loss, in %
    return 100 * (summary["after"][key] / summary["before"][key] - 1)

def wins(results, side="after"):
    return sum(e["success"] for r in results for e in r[side]["per_episode"]), sum(len(r[side]["per_episode"]) for r in results)

rows = []
for f in order + ["all"]:
    rs = scenes if f == "all" else fam.get(f, [])
    if not rs: continue
    s = summarize(rs)
    down = s["loss_obs_down"]; rdown = s["rollouts_down"]
    kb, n = wins(rs, "before"); ka, _ = wins(rs, "after"); p = paired_success(rs)
    rows.append({"family": f, "scenes": len(rs),
                 "expert loss before -> after": f"{s['before']['world_model_loss']:.5f} -> {s['after']['world_model_loss']:.5f} ({change(s):+.1f}%, down in {down}/{len(rs)})",
                 "rollouts loss before -> after": f"{s['before']['world_model_loss_rollouts']:.5f} -> {s['after']['world_model_loss_rollouts']:.5f} ({change(s, 'world_model_loss_rollouts'):+.1f}%, down in {rdown}/{len(rs)})",
                 "success before (never)": rate(kb, n), "success after (always)": rate(ka, n),
                 "paired won/lost": f"{p['won']}/{p['lost']}", "McNemar p": f"{p['p']:.3g}",
                 "steps kept (median)": sorted(r['adaptation']['best_step'] or 0 for r in rs)[len(rs)//2]})
print(markdown_table(rows))

# auto: the ttt.trigger=auto run's own scene files; its decisions are checked against those measured alone
# (auto_decisions.json) and, where it fired, its figures after against the always run's
# (the 1,000-step policy's auto_decisions.json, where one lies beside the results)
decisions = F.parents[1] / "auto_decisions.json"
dec = {d["scene"]: d for d in json.loads(decisions.read_text())} if decisions.is_file() else {}
auto = {r["scene"]: r for r in (json.loads(p.read_text())["result"]
                                for p in sorted((F / "trigger/auto/ttt/scenes").glob("*.json")))}
always = {r["scene"]: r for r in scenes}
for name, r in auto.items():
    if dec:
        assert r["triggered"] == dec[name]["fires"], f"{name}: the auto run decided otherwise than auto_decisions.json"
    assert r["after"] == (always[name]["after"] if r["triggered"] else r["before"]), name
arows = []
for f in order:
    rs = [r for r in auto.values() if "+".join(r["shift"]) == f]
    planned = [r for r in scenes if "+".join(r["shift"]) == f]  # the family's scenes, as the always run has them
    if not rs or len(rs) < len(planned):
        arows.append({"family": f, "fired": "-", "success never": "-", "success auto": "-", "success always": "-",
                      "auto vs never won/lost": f"auto run finished {len(rs)}/{len(planned)} scenes"})
        continue
    kb, n = wins(rs, "before"); ka, _ = wins(rs, "after"); kw, _ = wins([always[r["scene"]] for r in rs], "after")
    p = paired_success(rs)
    arows.append({"family": f, "fired": f"{sum(r['triggered'] for r in rs)}/{len(rs)}", "success never": rate(kb, n),
                  "success auto": rate(ka, n), "success always": rate(kw, n),
                  "auto vs never won/lost": f"{p['won']}/{p['lost']} (p={p['p']:.3g})"})
if len(auto) == len(scenes):
    rs = list(auto.values()); kb, n = wins(rs, "before"); ka, _ = wins(rs, "after"); kw, _ = wins(scenes, "after")
    p = paired_success(rs)
    arows.append({"family": "all shifted", "fired": f"{sum(r['triggered'] for r in rs)}/{len(rs)}", "success never": rate(kb, n),
                  "success auto": rate(ka, n), "success always": rate(kw, n),
                  "auto vs never won/lost": f"{p['won']}/{p['lost']} (p={p['p']:.3g})"})
un = [json.loads(p.read_text())["result"] for p in sorted((F / "unshifted/ttt/scenes").glob("*.json"))]
if un:
    kb, n = wins(un, "before"); ka, _ = wins(un, "after"); p = paired_success(un)
    arows.append({"family": "unshifted", "fired": f"{sum(r['triggered'] for r in un)}/{len(un)}", "success never": rate(kb, n),
                  "success auto": rate(ka, n), "success always": "-", "auto vs never won/lost": f"{p['won']}/{p['lost']} (p={p['p']:.3g})"})
print()
print(markdown_table(arows))

# online against explore then adapt, on the scenes online finished
on = {r["scene"]: r for r in (json.loads(p.read_text())["result"]
                           for p in sorted((F / "online/online/ttt/scenes").glob("*.json")))}
orows = []
for name, r in on.items():
    a = always.get(name)
    rel = lambda side, fig: f"{100*(side[fig]-r['before'][fig])/r['before'][fig]:+.1f}%"
    solved = lambda result, side: "{}/{}".format(*wins([result], side))
    orows.append({"scene": name, "success before": solved(r, "before"),
                  "explore then adapt": solved(a, "after") if a else "-", "online": solved(r, "after"),
                  "expert loss: explore then adapt / online": f"{rel(a['after'], 'world_model_loss') if a else '-'} / {rel(r['after'], 'world_model_loss')}",
                  "rollouts loss: explore then adapt / online": f"{rel(a['after'], 'world_model_loss_rollouts') if a else '-'} / {rel(r['after'], 'world_model_loss_rollouts')}",
                  "online steps": r["adaptation"]["steps"]})
if on:
    rs = list(on.values()); p = paired_success(rs)
    ka, n = wins(rs, "after"); kb, _ = wins(rs, "before")
    ea = [always[name] for name in on if name in always]; ke, ne = wins(ea, "after")
    # online against explore then adapt, paired by the same test episodes
    q = paired_success([{"before": s["after"], "after": on[s["scene"]]["after"]} for s in ea])
    orows.append({"scene": f"pooled ({len(rs)} scenes)", "success before": f"{kb}/{n}", "explore then adapt": f"{ke}/{ne}",
                  "online": f"{ka}/{n} (vs before: {p['won']}/{p['lost']}, p={exact(p)}; vs explore then adapt: "
                            f"{q['won']}/{q['lost']}, p={exact(q)})", "expert loss: explore then adapt / online": "",
                  "rollouts loss: explore then adapt / online": "", "online steps": ""})
print()
print(markdown_table(orows))
# the shipped exploration (the policy, the baseline run) against random actions (the previous default, explore/random)
rnd = {r["scene"]: r for r in (json.loads(p.read_text())["result"]
                            for p in sorted((F / "explore/random/ttt/scenes").glob("*.json")))}
erows = []
for f in order + ["all"]:
    rs = [r for r in (scenes if f == "all" else fam.get(f, [])) if r["scene"] in rnd]
    if not rs: continue
    rr = [rnd[r["scene"]] for r in rs]
    sr, sp = summarize(rr), summarize(rs)
    kr, n = wins(rr, "after"); kp, _ = wins(rs, "after")
    # the policy's exploration against random's, paired by the same test episodes after TTT
    q = paired_success([{"before": a["after"], "after": b["after"]} for a, b in zip(rr, rs)])
    erows.append({"family": f, "scenes": len(rs), "expert loss change: random / policy": f"{change(sr):+.1f}% / {change(sp):+.1f}%",
                  "down in: random / policy": f"{sr['loss_obs_down']} / {sp['loss_obs_down']} of {len(rs)}",
                  "success after: random": rate(kr, n), "success after: policy": rate(kp, n),
                  "policy vs random won/lost": f"{q['won']}/{q['lost']} (p={q['p']:.3g})"})
if erows:  # a run without the explore/random variant (ttt_lift_1000) has no such table
    print()
    print(markdown_table(erows))
# the table-colour test scenes on the quickstart's other training seeds (training_seeds/<policy>/), beside seed 0's
T = F.parents[1] / "training_seeds"
policies = ({"steps600-s0": fam.get("table_color", [])} | {
    d.name: [json.loads(p.read_text())["result"] for p in sorted((d / "ttt_ablations/baseline/ttt/scenes").glob("*.json"))]
    for d in sorted(T.glob("steps600-s*"))}) if T.is_dir() else {}
srows = []
for name, rs in list(policies.items()) + ([("pooled", [r for rs in policies.values() for r in rs])] if len(policies) > 1 else []):
    if not rs: continue
    s = summarize(rs); kb, n = wins(rs, "before"); ka, _ = wins(rs, "after"); p = paired_success(rs)
    srows.append({"policy": name, "scenes": len(rs),
                  "expert loss change": f"{change(s):+.1f}% (down in {s['loss_obs_down']}/{len(rs)})",
                  "success before": rate(kb, n), "success after": rate(ka, n),
                  "paired won/lost": f"{p['won']}/{p['lost']} (p={p['p']:.3g})",
                  "per scene": ", ".join("{}->{}".format(wins([r], "before")[0], wins([r], "after")[0]) for r in rs)})
if srows:
    print()
    print(markdown_table(srows))
json.dump({"always": rows, "auto": arows, "online": orows, "explore": erows, "training_seeds": srows},
          open(F.parent / "tables.json", "w"), indent=1)
