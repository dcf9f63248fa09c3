"""benchmarks/make_paper_field.py: the tiling's memory measure and the field's checksum."""
import json
import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import make_paper_field as M  # noqa: E402
import solver as S  # noqa: E402
import warm_runs  # noqa: E402


def test_tile_memory_is_one_for_a_tiled_field_and_small_for_noise():
    g = torch.Generator().manual_seed(0)
    tile = torch.randn(3, 16, 24, generator=g, dtype=torch.float64)
    m = M.tile_memory(tile.repeat(1, 4, 4), 4, 4)
    assert abs(m["r_x"] - 1) < 1e-12 and abs(m["r_y"] - 1) < 1e-12 and abs(m["tile_share"] - 1) < 1e-12
    m = M.tile_memory(torch.randn(3, 64, 96, generator=g, dtype=torch.float64), 4, 4)
    assert abs(m["r_x"]) < 0.05 and abs(m["r_y"]) < 0.05
    assert abs(m["tile_share"] - 1 / 16) < 0.02          # white noise: a 16th of the modes, of the variance


def test_spin_up_writes_the_field_its_checksum_and_statistics(tmp_path):
    out = tmp_path / "fields" / "f.h5"
    r = warm_runs.run([sys.executable, os.path.join(ROOT, "benchmarks", "make_paper_field.py"), "--preset", "demo",
                       "--bank", os.path.join(ROOT, "data", "demo_field.h5"), "--tile", "1", "1", "--time", "0.2",
                       "--every", "0.1", "--device", "cpu", "--out", str(out), "--stats", str(tmp_path / "st")],
                      timeout=300, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.load(open(tmp_path / "fields" / "f.json"))
    assert s["sha256"] == S.field_sha256(S.load_field(str(out)))   # what refine_es.py records
    assert len(s["memory"]) == 3 and all(row["tile_share"] == 1.0 for row in s["memory"])
    st = json.load(open(tmp_path / "st" / "summary.json"))
    assert st["stats_samples"] > 0 and st["u_tau"][0] > 0


def test_the_tiling_counts_as_forgotten_when_its_share_reaches_its_late_level():
    import plot_tile_memory as T
    t = [0, 5, 10, 15, 20, 25, 30, 35]
    share = [1.0, 0.99, 0.6, 0.12, 0.08, 0.10, 0.09, 0.07]   # late half: 0.08 0.10 0.09 0.07 -> level 0.10
    assert T.forgotten_at(t, share) == (20.0, 0.10)
