"""rliable's numbers for the score matrices preflab's report computed its own from.

Reads `preflab bench report --json` on stdin; prints, for each aggregate, rliable's IQM of
every method, IQM(DTR) - IQM(X) and P(DTR > X) (point and 95% percentile interval, 50 000
stratified bootstrap replicates unless `--reps N`), every cell's mean interval, and scipy's Welch test with
Holm's correction of DTR against the baselines. tests/rliable_crosscheck.rs compares them.
Needs rliable 1.2.0 (with arch 7.2.0, pandas 2.3.3; scripts/requirements.txt).
"""
import json
import sys

import numpy as np
from rliable import library, metrics
from scipy import stats

# rliable's default is 50 000; `--reps N` takes fewer (its P(improvement) calls scipy's
# Mann-Whitney per task and replicate: 50 000 take about 8 minutes here, 4000 about 40 s).
REPS = int(sys.argv[sys.argv.index("--reps") + 1]) if "--reps" in sys.argv else 50_000


def interval(point, ci):
    return {"point": float(point), "lo": float(ci[0][0]), "hi": float(ci[1][0])}


def main():
    report = json.load(sys.stdin)
    out = {"aggregates": [], "cells": []}
    for table in report["aggregates"]:
        agg = table["aggregate"]
        # rliable's layout: runs x tasks.
        scores = {m: np.array(v, dtype=float).T for m, v in agg["scores"].items()}
        rs = np.random.RandomState(0)
        point, ci = library.get_interval_estimates(
            scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=REPS, random_state=rs)
        iqm = {m: interval(point[m][0], ci[m]) for m in scores}
        pairs = {m: [scores["DTR"], scores[m]] for m in scores if m != "DTR"}
        p_point, p_ci = library.get_interval_estimates(
            pairs, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps=REPS,
            random_state=np.random.RandomState(1))
        d_point, d_ci = library.get_interval_estimates(
            pairs, lambda x, y: np.array([metrics.aggregate_iqm(x) - metrics.aggregate_iqm(y)]), reps=REPS,
            random_state=np.random.RandomState(2))
        versus = []
        for c in table["comparisons"]:
            cells = {x["method"]: x for x in report["cells"]
                     if x["dataset"] == c["dataset"] and x["suite"] == table["suite"] and x["split"] == table["split"]
                     and x["protocol"] == table["protocol"] and x["steps"] == table["steps"]}
            a, b = cells[c["a"]]["scores"], cells[c["b"]]["scores"]
            t = stats.ttest_ind(a, b, equal_var=False)
            versus.append({"dataset": c["dataset"], "b": c["b"], "p": float(t.pvalue), "t": float(t.statistic)})
        # Holm, step-down at 5%.
        order = sorted(range(len(versus)), key=lambda i: versus[i]["p"])
        alive = True
        for rank, i in enumerate(order):
            alive = alive and versus[i]["p"] <= 0.05 / (len(versus) - rank)
            versus[i]["holds"] = alive
        out["aggregates"].append({
            "steps": table["steps"], "iqm": iqm,
            "diff": {m: interval(d_point[m][0], d_ci[m]) for m in pairs},
            "p_improvement": {m: interval(p_point[m][0], p_ci[m]) for m in pairs},
            "comparisons": versus,
        })
    # Per-cell intervals of DTR's cells in the aggregates' tables (each takes seconds in arch).
    tables = {(t["suite"], t["split"], t["protocol"], t["steps"]) for t in report["aggregates"]}
    for c in report["cells"]:
        if len(c["scores"]) < 2 or c["method"] != "DTR" or (c["suite"], c["split"], c["protocol"], c["steps"]) not in tables:
            continue
        x = {"cell": np.array(c["scores"], dtype=float)[:, None]}
        point, ci = library.get_interval_estimates(x, lambda s: np.array([np.mean(s)]), reps=REPS,
                                                   random_state=np.random.RandomState(3))
        out["cells"].append({"dataset": c["dataset"], "method": c["method"], "steps": c["steps"],
                             "split": c["split"], "protocol": c["protocol"], "suite": c["suite"],
                             "interval": interval(point["cell"][0], ci["cell"])})
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
