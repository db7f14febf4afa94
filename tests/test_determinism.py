"""The same closed loop twice, in two fresh processes with different hash seeds: bit-identical results.

String hashing (set and dict order of ids, lane names, track ids) changes with ``PYTHONHASHSEED``; nothing
that decides a trajectory or a score may depend on it.  ``nutruck benchmark`` runs the expert with pure
pursuit on two shipped scenes (the Argoverse 2 forecasting scenario and CommonRoad's Lankershim) in all three
challenges (the reactive one with IDM agents); every result column and every saved rollout array must be
the same bits.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pandas as pd

from nutruck.scenario.io import DEFAULT_DATA

SCENES = [DEFAULT_DATA / "av2" / "forecasting", DEFAULT_DATA / "commonroad" / "USA_Lanker-1_1_T-1.xml"]


def _benchmark(out, hash_seed: str) -> None:
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    data = [a for p in SCENES for a in ("--data", str(p))]
    r = subprocess.run([sys.executable, "-m", "nutruck.cli", "benchmark", "--planner", "expert", "--controller", "pure-pursuit",
                        "--challenge", "all", *data, "--no-filter", "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr


def test_two_processes_with_different_hash_seeds_give_the_same_bits(tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    for out, seed in zip(runs, ("0", "4242")):
        _benchmark(out, seed)
    a, b = (pd.read_parquet(r / "results.parquet").drop(columns=["batch_wall_s"]) for r in runs)
    assert len(a) == 6 and not a["failed"].any()  # 2 scenes x 3 challenges
    pd.testing.assert_frame_equal(a, b, check_exact=True)  # NaN == NaN, everything else bit for bit
    files = sorted(p.relative_to(runs[0]) for p in (runs[0] / "rollouts").rglob("*.npz"))
    assert len(files) == 6 and files == sorted(p.relative_to(runs[1]) for p in (runs[1] / "rollouts").rglob("*.npz"))
    for f in files:
        with np.load(runs[0] / f) as x, np.load(runs[1] / f) as y:
            assert x.files == y.files
            for k in x.files:
                assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), (f, k)
