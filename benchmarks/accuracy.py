#!/usr/bin/env python
"""Relative-pose accuracy against the truth, in the paper's Table 1 layout.

usage: python benchmarks/accuracy.py CASE [CASE ...]

Fits every case (as ``spinereport run`` does, without the report), pools the
relative-pose errors per modality and region over the cases, and prints mean, SD and
RMSE per component (rx, ry, rz in degrees; tx, ty, tz in mm), with the per-case figures
and the worst absolute error.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import stats, table  # noqa: E402

# The package of this tree, not whichever is installed (comparing two checkouts).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from spinereport.levels import region_of  # noqa: E402
from spinereport.pipeline import run_case  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="+")
    a = ap.parse_args(argv)
    pooled = defaultdict(list)
    for c in a.cases:
        t0 = time.perf_counter()
        res = run_case(c).result
        if not res.errors:
            print(f"{c}: no truth; skipped from the table")
            continue
        for lv, e in res.errors.items():
            pooled[(res.modality, region_of(lv))].append(e)
        worst = max(res.errors.items(), key=lambda kv: np.abs(kv[1][:3]).max())
        ok = sum(r.status == "ok" for r in res.levels.values())
        print(f"{c}: {res.modality}, {ok}/{len(res.levels)} levels fitted, {time.perf_counter() - t0:.1f} s; "
              f"worst rotation error {worst[0]} {np.round(worst[1][:3], 2).tolist()} deg")
    rows = []
    for (mod, region), E in sorted(pooled.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        mean, sd, rmse = stats(np.array(E))
        label = f"{mod} n={len(E)}"
        rows += [(region, label, "Mean", mean), (region, "", "SD", sd), (region, "", "RMSE", rmse)]
    table(rows, "\nRelative-pose error (estimate - truth), pooled over the cases")
    return 0


if __name__ == "__main__":
    sys.exit(main())
