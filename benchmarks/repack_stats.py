"""Rewrite evaluate.py stats files as evaluate.py writes them now (lossless shuffle + gzip), checked value for value:

    python benchmarks/repack_stats.py results/paper/eval/parts/*/stats_*.h5

Files written before the compression keep the same attributes, groups and arrays, about half the size. Each file
is read back and compared with the original before it replaces it (atomically).
"""
import argparse
import os
import sys

import h5py
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import evaluate as E  # noqa: E402


def read(path):
    attrs, data, gattrs = {}, {}, {}
    with h5py.File(path, "r") as h:
        attrs.update(h.attrs)

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                data[name] = obj[()]
            elif len(obj.attrs):
                gattrs[name] = dict(obj.attrs)
        h.visititems(visit)
    return attrs, data, gattrs


def same(a, b):
    (a0, a1, a2), (b0, b1, b2) = a, b
    eq = lambda x, y: np.array_equal(np.asarray(x), np.asarray(y), equal_nan=np.asarray(x).dtype.kind == "f")
    return (a0.keys() == b0.keys() and all(eq(a0[k], b0[k]) for k in a0)
            and a1.keys() == b1.keys() and all(eq(a1[k], b1[k]) and np.asarray(a1[k]).dtype == np.asarray(b1[k]).dtype
                                               for k in a1)
            and a2.keys() == b2.keys() and all(a2[g].keys() == b2[g].keys() and all(eq(a2[g][k], b2[g][k]) for k in a2[g])
                                               for g in a2))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+", help="evaluate.py stats_<case>.h5 files, rewritten in place")
    args = ap.parse_args()
    for f in args.files:
        if not os.path.isfile(f):
            sys.exit(f"repack_stats.py: error: no file {f}")
        before, size = read(f), os.path.getsize(f)
        tmp = f + ".repack"
        E.write_stats_h5(tmp, *before)
        if not same(before, read(tmp)):
            os.remove(tmp)
            sys.exit(f"repack_stats.py: error: {f} does not read back the same; left as it was")
        os.replace(tmp, f)
        print(f"{f}: {size / 2**20:.1f} -> {os.path.getsize(f) / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
