"""The paper's Table I beside ours with the two cars, with 95% intervals (bootstrap for medians,
exact binomial for counts): results/examples/table1-paper-lc500-lc500paper.md.

    python results/examples/make_threeway.py results/paper-table1 \
        results/paper-table1-lc500-paper > results/examples/table1-paper-lc500-lc500paper.md
"""
import sys

from drifteval.analysis import stats

lc500, lc500p = sys.argv[1], sys.argv[2]
# Weiss et al., Table I (paper/emergent-drifting-winter.tex): per speed and controller, median
# mean and max |e - e_ref| (m), N |beta| > 10 deg, N departed, out of 100 runs.
PAPER_TABLE_I = {
    (15, "mpc"): ("0.004", "0.126", "0", "0"), (15, "esc"): ("0.023", "0.162", "0", "0"),
    (20, "mpc"): ("0.013", "0.311", "13", "0"), (20, "esc"): ("0.076", "0.44", "3", "0"),
    (25, "mpc"): ("0.067", "0.847", "26", "3"), (25, "esc"): ("0.27", "1.17", "14", "7"),
}
QUANTITIES = ("median mean |e-e_ref| m", "median max |e-e_ref| m", "N |beta|>10 deg", "N departed")
paper = {(v, arm, q): value for v in (15, 20, 25) for arm in ("esc", "mpc")
         for q, value in zip(QUANTITIES, PAPER_TABLE_I[v, arm])}
QUANT = {"median mean |e-e_ref| m": "mean_abs_lat_err_m", "median max |e-e_ref| m": "max_abs_lat_err_m",
         "N |beta|>10 deg": "n_beta_over_10deg", "N departed": "n_departed"}

def cells(folder):
    runs = stats.load_runs(folder)
    med = stats.median_ci_table(runs, metrics=("mean_abs_lat_err_m", "max_abs_lat_err_m"))
    t1 = stats.table_one(folder)
    out = {}
    for (v, arm, q), p in paper.items():
        col = QUANT[q]
        if col.startswith("n_"):
            row = t1[(t1.v_ref_mps == v) & (t1.arm == arm)].iloc[0]
            k, n = int(row[col]), int(row["n_ok"])
            lo, hi = stats.count_ci(k, n)
            out[(v, arm, q)] = (f"{k} [{lo:.0f}, {hi:.0f}]", lo <= float(p) <= hi)
        else:
            r = med[(med.v_ref_mps == v) & (med.arm == arm) & (med.metric == col)].iloc[0]
            out[(v, arm, q)] = (f"{r['median']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]",
                                r["ci_low"] <= float(p) <= r["ci_high"])
    return out

a, b = cells(lc500), cells(lc500p)
print("| V | arm | quantity | paper | lc500 [95% CI] | in CI | lc500-paper [95% CI] | in CI |")
print("|---|---|---|---|---|---|---|---|")
yes = lambda f: "yes" if f else "no"
for key, p in paper.items():
    v, arm, q = key
    print(f"| {v} | {arm} | {q} | {p} | {a[key][0]} | {yes(a[key][1])} | {b[key][0]} | {yes(b[key][1])} |")
print(f"\nInside the interval: lc500 {sum(x[1] for x in a.values())} of {len(a)}, "
      f"lc500-paper {sum(x[1] for x in b.values())} of {len(b)}.", file=sys.stderr)
