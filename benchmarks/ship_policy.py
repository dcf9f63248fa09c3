"""ship_policy.py: a trained actor made into a shipped policy, with the measurements behind it.

Copies a policy file written by pretrain_marl.py or refine_es.py (policy.py's format) to OUT and adds
to its metadata, from evaluate.py summaries of that same file:
  shipped_dr       {summary label: DR, its block standard error, window, initial field, net saving, DR of
                    opposition control in the same run, evaluate.py's commit}, one entry per --eval
  shipped_from     the source file and its sha256; shipped_commit; saved_at becomes the shipping time
The training metadata (command, commit, env_actuations, updates, ...) is kept as it is. The case of each
summary is the one that ran this very file (by sha256) or the same weights in another file (by
policy.weights_sha256, e.g. the deployed policy saved again by a later generation that kept it; --case
names it instead); an --eval whose case ran other weights (its sha256s, else its file name) is refused:
the numbers would not be this policy's. A summary of the copy already shipped at OUT from this same file
counts as this file's, so a shipped policy gains the evaluations run on it by shipping again with all its
--eval.
A JSON twin (OUT with .json) holds the metadata for a reader without torch.

Launch:
    python benchmarks/ship_policy.py --policy runs/mfu_marl/policy.pt --eval mfu=runs/eval_mfu/summary.json
    python benchmarks/ship_policy.py --eval mfu=runs/eval_mfu/summary.json --eval paper=runs/eval_paper/summary.json
    python benchmarks/ship_policy.py --policy runs/mfu_imitation/policy.pt --out policies/opposition_imitation_mfu.pt \
        --eval mfu=runs/eval_mfu_imitation/summary.json --eval paper=runs/eval_paper_imitation50/summary.json
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import policy as P  # noqa: E402
import solver as S  # noqa: E402


@dataclass
class Args:
    policy: str = S.option("runs/mfu_marl/policy.pt", "the policy file to ship (policy.py's format)")
    out: str = S.option("policies/gru_marl_mfu.pt", "the shipped file (and OUT.json beside it, .pt replaced)")
    eval: list = S.option([], "LABEL=PATH: an evaluate.py summary.json of this policy "
                          "(repeatable; e.g. mfu=..., paper=...)", action="append", metavar="LABEL=PATH")
    case: str = S.option("", "the case of the summaries that ran this policy ('' = the one whose policy_sha256 is "
                         "this file's, else gru_marl; e.g. es, or a NAME of evaluate.py --policy NAME=PATH)")


def eval_entry(path: str, case: str, policy_path: str, shas: set, weights: str) -> dict:
    """The numbers of one summary's case that ran this policy (shas: the sha256 of its file and of its
    shipped copy; weights: policy.weights_sha256 of its network)."""
    if not os.path.isfile(path):
        raise S.SolverError(f"--eval {path}: not found")
    try:
        s = json.load(open(path))
    except ValueError as e:
        raise S.SolverError(f"--eval {path}: not JSON ({S.one_line(e)})") from None
    ran_this = lambda c: c.get("policy_sha256") in shas or c.get("policy_weights_sha256") == weights
    if not case:   # the case that ran this very file, or these weights
        case = next((k for k, c in s.get("cases", {}).items() if ran_this(c)), "gru_marl")
    c = s.get("cases", {}).get(case)
    if not c or c.get("status") != "ok" or c.get("dr") is None:
        raise S.SolverError(f"--eval {path}: no finished '{case}' case")
    sha, ran = c.get("policy_sha256"), os.path.basename(str(c.get("policy") or ""))
    # summaries written before evaluate.py recorded the sha256 are matched by file name
    if sha and not ran_this(c) or not sha and ran and ran != os.path.basename(policy_path):
        raise S.SolverError(f"--eval {path}: its '{case}' case ran {c.get('policy')}, not {policy_path}")
    opp = s["cases"].get("opposition", {})
    keys = ("dr", "dr_se", "net_saving", "t_window", "n_blocks", "block_time", "block_plateau", "u_tau",
            "re_tau_eff", "pumping_power", "wall_power")
    cfg = s.get("config", {})
    return dict({k: c.get(k) for k in keys}, preset=s.get("preset"), grid=s.get("grid"), init=cfg.get("init"),
                init_member=cfg.get("init_member"), device_name=s.get("device_name"),
                git_commit=s.get("git_commit"), summary=S.project_path(path), case=case,
                opposition_dr=opp.get("dr"), opposition_dr_se=opp.get("dr_se"))


def main(argv=None) -> int:
    a, _ = S.parse_config(Args, argv, __doc__)
    return S.report_errors(lambda: run(a), S.SolverError, P.CheckpointError)


def run(a: Args) -> int:
    net, meta = P.load_policy(a.policy)
    sha = S.file_sha256(a.policy)
    shas = {sha}
    if os.path.isfile(a.out) and P.load_policy(a.out)[1].get("shipped_from_sha256") == sha:
        shas.add(S.file_sha256(a.out))                    # the copy shipped from this file before
    shipped = {}
    for item in a.eval:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise S.SolverError(f"--eval {item!r}: give LABEL=PATH")
        shipped[label] = eval_entry(path, a.case, a.policy, shas, P.weights_sha256(net))
    meta = dict(meta, shipped_dr=shipped, shipped_from=S.project_path(a.policy),
                shipped_from_sha256=sha, shipped_commit=S.git_commit())
    meta.pop("saved_at", None)                            # save_policy stamps the shipping time
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    P.save_policy(a.out, net, meta)
    _, meta = P.load_policy(a.out)                        # what a user reads back
    S.write_json(os.path.splitext(a.out)[0] + ".json", S.strict_json(meta))
    for label, e in shipped.items():
        se = f" +- {e['dr_se']:.4f}" if e["dr_se"] is not None else ""
        print(f"{label}: DR {e['dr']:.4f}{se} over {e['t_window']} t.u. ({e['preset']})")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
