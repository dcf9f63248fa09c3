"""One evaluation folder, as analyze.py reads it, from an evaluation run in parts from one initial field:

    python evaluate.py --preset paper --init runs/fields/paper_field.h5 --cases noctrl,opposition,es --run-name eval_es
    python evaluate.py --preset paper --init runs/fields/paper_field.h5 --cases noctrl,gru_marl --run-name eval_gru
    python benchmarks/merge_eval.py runs/eval_es runs/eval_gru --out runs/eval_paper
    python analyze.py runs/eval_paper

Why parts: a part fits one short GPU call on a fresh machine (field and all), and the evaluation's checkpoint
(whole paper-domain flows) is too large to carry to another machine.

Each part runs its own non-actuated case, and each case keeps its DR against the non-actuated run of its own
part. The parts must share their settings and their initial field (summary.json's init_sha256): then their
non-actuated runs are the same flow, and the merged folder holds the first part's. The relative difference of
the parts' non-actuated mean dp/dx is recorded (0 when the runs are bitwise the same). With
--allow-other-fields, parts from fields made again on other machines (the same flow statistically, not bit for
bit) are merged too, and the summary says so (same_field false). Every other case must
sit in exactly one part. Writes OUT/stats_<case>.h5 (copies), OUT/summary.json (the first part's settings,
the cases merged in the four-case order, and `parts`: each part's cases, field, reference, card and timing),
OUT/tab_dr.md, and refine_es.py's es_log.jsonl / es_summary.json where a part holds them. Files are written
atomically.
"""
import argparse
import json
import os
import shutil
import sys
from types import SimpleNamespace

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate as E  # noqa: E402
import solver as S  # noqa: E402

ORDER = ("noctrl", "opposition", "gru_marl", "es")
# what must agree between the parts for their cases to stand in one table
SAME = ("preset", "grid", "det_index", "dt", "actuation_interval", "t_settle", "dtype")
SAME_CONFIG = ("steps_per_actuation", "window_baseline", "window_learnt", "block_min", "opposition_alpha",
               "opposition_every", "reset_every", "stats_every", "seed", "init_member", "pdf_bins", "pdf_range_u",
               "pdf_range_w", "map_bins", "map_range_u", "map_range_w", "action_bins", "snapshots")


class MergeError(Exception):
    pass


def read_part(folder):
    path = os.path.join(folder, "summary.json")
    try:
        with open(path) as f:
            s = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise MergeError(f"{path}: not a finished evaluation ({S.one_line(e)})") from None
    if not isinstance(s, dict) or "cases" not in s or "noctrl" not in s["cases"]:
        raise MergeError(f"{path}: no non-actuated case")
    return s


def merge(folders, out, allow_other_fields=False):
    """The merged summary dict; the files written to `out`."""
    if len(folders) < 2:
        raise MergeError("give two or more evaluation folders")
    parts = [read_part(d) for d in folders]
    first, same_field = parts[0], bool(parts[0].get("init_sha256"))
    for d, s in zip(folders[1:], parts[1:]):
        bad = [k for k in SAME if s.get(k) != first.get(k)]
        bad += [f"config.{k}" for k in SAME_CONFIG if s["config"].get(k) != first["config"].get(k)]
        if bad:
            raise MergeError(f"{d}: settings differ from {folders[0]}'s: {', '.join(bad)}")
        if s.get("init_sha256") != first.get("init_sha256") or not first.get("init_sha256"):
            msg = (f"{d}: initial field {str(s.get('init_sha256'))[:12]} differs from {folders[0]}'s "
                   f"{str(first.get('init_sha256'))[:12]} (or a part records none)")
            if not allow_other_fields:
                raise MergeError(msg + "; --allow-other-fields merges them, each case against its own reference")
            print(f"note: {msg}")
            same_field = False
    source = {}
    for d, s in zip(folders, parts):
        for name in s["cases"]:
            if name == "noctrl":
                continue
            if name in source:
                raise MergeError(f"case {name} is in both {source[name]} and {d}")
            source[name] = d
    source = {"noctrl": folders[0], **source}
    names = [n for n in ORDER if n in source] + [n for n in source if n not in ORDER]
    by_dir = dict(zip(folders, parts))
    cases = {n: by_dir[source[n]]["cases"][n] for n in names}
    for n in names:
        src = os.path.join(source[n], f"stats_{n}.h5")
        if cases[n].get("status") == "ok" and not os.path.isfile(src):
            raise MergeError(f"{src}: missing")
    ref = first["cases"]["noctrl"]["dpdx_mean"]
    os.makedirs(out, exist_ok=True)
    files = []
    for n in names:
        src = os.path.join(source[n], f"stats_{n}.h5")
        if os.path.isfile(src):
            S.atomic_write(os.path.join(out, f"stats_{n}.h5"), lambda tmp, src=src: shutil.copyfile(src, tmp))
            files.append(f"stats_{n}.h5")
    for fn in ("es_log.jsonl", "es_summary.json"):   # the refinement curve, from the part that ran es
        p = os.path.join(source.get("es", ""), fn)
        if "es" in source and os.path.isfile(p):
            S.atomic_write(os.path.join(out, fn), lambda tmp, p=p: shutil.copyfile(p, tmp))
    merged = dict(first, run=S.project_path(out), cases=cases, files=files + ["tab_dr.md"],
                  wall_seconds=sum(s["wall_seconds"] for s in parts))
    merged.pop("wall_seconds_this_invocation", None)
    merged["same_field"] = same_field   # False: the parts' non-actuated runs are different flows
    merged["parts"] = [dict(run=s.get("run"), folder=S.project_path(d), cases=list(s["cases"]),
                            init_sha256=s.get("init_sha256"), noctrl_dpdx_mean=s["cases"]["noctrl"]["dpdx_mean"],
                            noctrl_dpdx_rel_diff=abs(s["cases"]["noctrl"]["dpdx_mean"] - ref) / abs(ref),
                            device_name=s.get("device_name"), git_commit=s.get("git_commit"),
                            wall_seconds=s.get("wall_seconds"), ms_per_actuation=s.get("ms_per_actuation"))
                       for d, s in zip(folders, parts)]
    for k in ("ms_per_actuation", "ms_per_step_per_member"):
        merged.pop(k, None)     # per part, in `parts`
    merged["notes"] = dict(first.get("notes", {}), parts=(
        "merged by benchmarks/merge_eval.py from evaluations run in parts from one initial field; each case's DR "
        "is against the non-actuated run of its own part; the non-actuated row is the first part's"))
    S.write_json(os.path.join(out, "summary.json"), merged)
    cfg = SimpleNamespace(**first["config"])
    table = E.markdown_tables(cases, [SimpleNamespace(name=n, label=cases[n].get("label", n)) for n in names], cfg)
    S.write_text(os.path.join(out, "tab_dr.md"), table)
    return merged


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("folders", nargs="+", help="evaluate.py run folders (summary.json, stats_<case>.h5), "
                                               "the first one's non-actuated case kept")
    ap.add_argument("--out", required=True, help="the merged folder, analyze.py's input")
    ap.add_argument("--allow-other-fields", action="store_true",
                    help="merge parts that started from different initial fields (noted in the output)")
    a = ap.parse_args(argv)
    try:
        m = merge(a.folders, a.out, a.allow_other_fields)
    except (MergeError, OSError, KeyError) as e:
        print(f"merge_eval.py: error: {S.one_line(e)}", file=sys.stderr)
        return 2
    print(open(os.path.join(a.out, "tab_dr.md")).read())
    for p in m["parts"]:
        print(f"part {p['folder']}: {', '.join(p['cases'])}; field {str(p['init_sha256'])[:12]}; noctrl dp/dx "
              f"{p['noctrl_dpdx_mean']:.6e} (rel. diff. {p['noctrl_dpdx_rel_diff']:.1e}); {p['wall_seconds']:.1f} s")
    print(f"wrote {a.out}: {', '.join(m['files'])}, summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
