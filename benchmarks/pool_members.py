"""One controller's DR pooled over several independent starts: evaluate.py summaries of the same
cases run from different --init-member's of one bank, each DR against the uncontrolled flow of its
own batch. One 100-t.u. window of the mfu has a block standard error of 4-5 % in DR, mostly from
its uncontrolled reference; starts from different bank members give a spread to read the mean by.

    for m in 0 1 2 3 4 5 6; do
      python evaluate.py --preset mfu --init data/mfu_bank.h5 --init-member $m --gru-marl P \\
          --cases noctrl,opposition,gru_marl --window-learnt 100 --window-baseline 100 --run-name eval_m$m
    done
    python benchmarks/pool_members.py runs/eval_m*/summary.json --out results/.../pooled.json

A start is the --init file's checksum (init_sha256) with its member: two paper-domain fields made
from the same bank member are two starts.

    python benchmarks/pool_members.py results/paper/eval/field_*/summary.json results/paper/eval/summary.json

Per case: the mean over starts of the per-start DR with its standard error (spread / sqrt(n)); the
DR of the pooled means, 1 - mean(dp/dx of the case) / mean(dp/dx uncontrolled), the same starts in
both, with the standard error the runs' own block errors give it (what to read with two or three
starts); and the DR minus opposition's (--against) start by start: both read against the same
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
import policy as P  # noqa: E402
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


def net_saving(case, ref):
    """The net saving of one case against its start's uncontrolled flow, from its P_p and W_w by
    policy.expenditure (H = 1 in code units), so that summaries written before the wall's work was charged
    read as the later ones; the file's own number where P_p or W_w was not recorded."""
    if case.get("pumping_power") is None or case.get("wall_power") is None or ref.get("pumping_power") is None:
        return case["net_saving"]
    return P.net_saving(P.expenditure(case["pumping_power"], case["wall_power"]),
                        P.expenditure(ref["pumping_power"], ref.get("wall_power") or 0.0))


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
        rows.append(dict(run=s.get("run"), member=s["config"].get("init_member"), init_sha256=s.get("init_sha256", ""),
                         t_window=c["noctrl"]["t_window"],
                         **{k: dict(dr=c[k]["dr"], dr_se=c[k]["dr_se"], dpdx=c[k]["dpdx_mean"],
                                    dpdx_se=c[k].get("dpdx_se"), net_saving=net_saving(c[k], c["noctrl"])) for k in names}))
    starts = [(r["init_sha256"], r["member"]) for r in rows]
    if len(set(starts)) != len(starts):
        raise ValueError(f"the same start twice among the summaries (members {[r['member'] for r in rows]} "
                         "of the same --init file)")
    n, out = len(rows), {}
    ref = sum(r["noctrl"]["dpdx"] for r in rows) / n

    def rel_se(k, mean):   # relative block s.e. of the mean over starts of case k's dp/dx (None if not recorded)
        se = [r[k]["dpdx_se"] for r in rows]
        return None if None in se else math.sqrt(sum(x * x for x in se)) / n / abs(mean)
    ref_rel = rel_se("noctrl", ref)
    for k in cases:
        dr = [r[k]["dr"] for r in rows]
        mean, se = mean_se(dr)
        pm = sum(r[k]["dpdx"] for r in rows) / n
        rel = rel_se(k, pm)
        # case and reference are independent runs: their relative errors add in quadrature (the reference's
        # alone for noctrl itself, as evaluate.py gives it)
        pse = None if rel is None or ref_rel is None else (
            ref_rel if k == "noctrl" else pm / ref * math.sqrt(rel ** 2 + ref_rel ** 2))
        out[k] = dict(dr_mean=mean, dr_se_over_starts=se, dr_of_pooled_means=1 - pm / ref,
                      dr_of_pooled_means_se=pse,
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
    print(f"| case | DR, mean over {len(rows)} starts ± s.e. | DR of the pooled dp/dx ± block s.e. | net saving | "
          f"minus {a.against}, paired | per start |")
    print("|---|---|---|---|---|---|")
    for k, v in pooled.items():
        diff = f"{100 * v[vs]:+.1f} ± {100 * v[vs + '_se']:.1f}" if vs in v else "–"
        print(f"| {k} | {100 * v['dr_mean']:.1f} % ± {100 * v['dr_se_over_starts']:.1f} % | "
              f"{100 * v['dr_of_pooled_means']:.1f} %"
              + (f" ± {100 * v['dr_of_pooled_means_se']:.1f} %" if v["dr_of_pooled_means_se"] is not None else "")
              + f" | {100 * v['net_saving_mean']:.1f} % | {diff} | "
              + ", ".join(f"{100 * x:.1f}" for x in v["dr_per_start"]) + " |")
    if a.out:
        doc = dict(what="DR pooled over independent starts (benchmarks/pool_members.py)",
                   sources=a.summaries, cases_from=a.cases_from, starts=rows, pooled=pooled)
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        S.write_json(a.out, doc, indent=1)   # atomic; a single start's NaN s.e. becomes null


if __name__ == "__main__":
    main()
