"""One controller's DR pooled over several independent starts: evaluate.py summaries of the same
cases run from different --init-member's of one bank, each DR against the uncontrolled flow of its
own batch. One 100-t.u. window of the mfu has a block standard error of 4-5 % in DR, mostly from
its uncontrolled reference; starts from different bank members give a spread to read the mean by.

    for m in 0 1 2 3 4 5 6; do
      python evaluate.py --preset mfu --init data/mfu_bank.h5 --init-member $m --gru-marl P \\
          --cases noctrl,opposition,gru_marl --window-learnt 100 --window-baseline 100 --run-name eval_m$m
    done
    python benchmarks/pool_members.py runs/eval_m*/summary.json --out results/.../pooled.json

Per case: the mean over starts of the per-start DR with its standard error (spread / sqrt(n)), the
DR of the pooled means, 1 - mean(dp/dx of the case) / mean(dp/dx uncontrolled), the same starts in
both, and the DR minus opposition's (--against) start by start: both read against the same
uncontrolled flow, so that flow's own fluctuation cancels from the difference (to first order).
Written as JSON (--out) and printed as a markdown table.

--cases-from takes the cases a summary lacks (e.g. opposition) from another run of the same start, only
where that run's uncontrolled flow is the same trajectory (the same mean dp/dx to --same-tol): the
evaluations are deterministic, so a case need not be run again beside every new policy.

    python benchmarks/pool_members.py runs/eval_final_m*/summary.json \
        --cases-from results/pretrain/mfu_marl/eval_ep12_members/m*_summary.json --out ...
"""
import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import solver as S  # noqa: E402


def borrow(summaries, donors, tol=1e-9):
    """Each summary's missing cases copied from the donor of the same start (marked borrowed_from), after
    checking that both uncontrolled flows have the same mean dp/dx (relative tol): the same trajectory."""
    by_member = {d["config"].get("init_member"): d for d in donors}
    for s in summaries:
        m = s["config"].get("init_member")
        d = by_member.get(m)
        if d is None:
            raise ValueError(f"--cases-from: no summary of start (member) {m}")
        a, b = (x["cases"].get("noctrl", {}).get("dpdx_mean") for x in (s, d))
        if a is None or b is None or abs(a - b) > tol * abs(a):
            raise ValueError(f"member {m}: uncontrolled mean dp/dx {a} in {s.get('run')}, {b} in {d.get('run')}: "
                             "not the same trajectory, so its cases cannot be borrowed")
        for k, v in d["cases"].items():
            if k not in s["cases"]:
                s["cases"][k] = {**v, "borrowed_from": d.get("run")}
    return summaries


def mean_se(x):
    """(mean, standard error of the mean) of a list: spread / sqrt(n), NaN for one value."""
    n = len(x)
    m = sum(x) / n
    return m, (math.sqrt(sum((a - m) ** 2 for a in x) / (n - 1) / n) if n > 1 else float("nan"))


def pool(summaries, against="opposition"):
    """summaries: evaluate.py summary dicts. Returns (per-start rows, per-case pooled dict); each case's DR
    minus the --against case's, paired by start, with its standard error, where that case ran."""
    rows, cases = [], None
    for s in summaries:
        c = s["cases"]
        if c.get("noctrl", {}).get("status") != "ok":
            raise ValueError(f"{s.get('run')}: no uncontrolled case to read the DR against")
        names = [k for k, v in c.items() if v.get("status") == "ok"]
        cases = names if cases is None else [k for k in cases if k in names]
        rows.append(dict(run=s.get("run"), member=s["config"].get("init_member"), t_window=c["noctrl"]["t_window"],
                         **{k: dict(dr=c[k]["dr"], dr_se=c[k]["dr_se"], dpdx=c[k]["dpdx_mean"],
                                    net_saving=c[k]["net_saving"]) for k in names}))
    members = [r["member"] for r in rows]
    if len(set(members)) != len(members):
        raise ValueError(f"the same start twice among the summaries (members {members})")
    n, out = len(rows), {}
    ref = sum(r["noctrl"]["dpdx"] for r in rows) / n
    for k in cases:
        dr = [r[k]["dr"] for r in rows]
        mean, se = mean_se(dr)
        out[k] = dict(dr_mean=mean, dr_se_over_starts=se, dr_of_pooled_means=1 - sum(r[k]["dpdx"] for r in rows) / n / ref,
                      net_saving_mean=sum(r[k]["net_saving"] for r in rows) / n, dr_per_start=dr, n=n)
    if against in out:   # paired by start: the same uncontrolled trajectory under both cases
        for k in out:
            d = [a - b for a, b in zip(out[k]["dr_per_start"], out[against]["dr_per_start"])]
            out[k][f"dr_minus_{against}"], out[k][f"dr_minus_{against}_se"] = mean_se(d)
    return rows, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("summaries", nargs="+", help="evaluate.py summary.json files, one per start")
    ap.add_argument("--out", default="", help="JSON file for the pooled result (written atomically)")
    ap.add_argument("--against", default="opposition", help="the case each DR is also compared with, start by start")
    ap.add_argument("--cases-from", nargs="+", default=[], metavar="SUMMARY",
                    help="summaries of other runs of the same starts: cases missing above are taken from them "
                         "where their uncontrolled flow is the same trajectory")
    ap.add_argument("--same-tol", type=float, default=1e-9,
                    help="relative difference of the uncontrolled mean dp/dx allowed for --cases-from")
    a = ap.parse_args()
    try:
        def read(paths):
            out = []
            for p in paths:
                with open(p) as f:
                    out.append(json.load(f))
            return out
        summaries = read(a.summaries)
        if a.cases_from:
            borrow(summaries, read(a.cases_from), a.same_tol)
        rows, pooled = pool(summaries, a.against)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        sys.exit(f"pool_members.py: error: {e}")
    vs = f"dr_minus_{a.against}"
    print(f"| case | DR, mean over {len(rows)} starts ± s.e. | DR of the pooled dp/dx | net saving | "
          f"minus {a.against}, paired | per start |")
    print("|---|---|---|---|---|---|")
    for k, v in pooled.items():
        diff = f"{100 * v[vs]:+.1f} ± {100 * v[vs + '_se']:.1f}" if vs in v else "–"
        print(f"| {k} | {100 * v['dr_mean']:.1f} % ± {100 * v['dr_se_over_starts']:.1f} % | "
              f"{100 * v['dr_of_pooled_means']:.1f} % | {100 * v['net_saving_mean']:.1f} % | {diff} | "
              + ", ".join(f"{100 * x:.1f}" for x in v["dr_per_start"]) + " |")
    if a.out:
        doc = dict(what="DR pooled over independent starts (benchmarks/pool_members.py)",
                   sources=a.summaries, cases_from=a.cases_from, starts=rows, pooled=pooled)
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        S.write_json(a.out, doc, indent=1)   # atomic; a single start's NaN s.e. becomes null


if __name__ == "__main__":
    main()
