#!/usr/bin/env python
"""Clinical parameters against the truth: Cobb, kyphosis, lordosis, apical axial rotation.

usage: benchmarks/clinical.py [--draws 5] [--patients all] [--levels T1-L5] [--work DIR]
                              [--pixel-mm MM] [--no-image-contours]
                              [--image-method METHOD] [--match-references LEVELS|all|none]

For every simulated patient of ``_draws.PATIENTS`` (normal and scoliotic spines, EOS
and the rotating table) and every click draw, the case is fitted and its clinical
parameters compared with those of the true standing poses (the same definitions, the
same anatomical frames). Errors (estimate − truth, degrees) are pooled over the draws
and patients and printed per group (kind × system) and overall: n, mean, SD, RMSE and
the largest |error|, with how often the estimate chose the truth's end vertebrae and
apex. Target: RMSE <= 1.0 deg for each of the four headline parameters.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _draws  # noqa: E402

PARAMS = ("cobb", "kyphosis_T4_T12", "kyphosis_T1_T12", "lordosis_L1_L5", "apical_axial_rotation",
          "plane_of_maximum_curvature.cobb")
TARGET = 1.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _draws.add_arguments(ap)
    ap.add_argument("--draws", type=int, default=5, help="click draws per patient (at least 5)")
    a = ap.parse_args(argv)
    recs = _draws.draws_from_arguments(ap, a)
    groups = defaultdict(lambda: defaultdict(list))
    ends = defaultdict(lambda: [0, 0, 0])
    seconds = []
    for p, k, rec in recs:
        g = f"{p.kind} {p.modality}"
        seconds.append(rec["seconds"])
        for name in PARAMS:
            if name in rec["clinical"]:
                e = rec["clinical"][name][2]
                groups[g][name].append(e)
                groups["all"][name].append(e)
        est, tru = rec["ends"].get("estimate"), rec["ends"].get("truth")
        if est and tru:
            for key in (g, "all"):
                ends[key][0] += 1
                ends[key][1] += est[:2] == tru[:2]
                ends[key][2] += est[2] == tru[2]
    path = _draws.describe(a)
    n_pat = len({p.name for p, _, _ in recs})
    print(f"Clinical parameters: estimate - truth (deg), {len(recs)} fits of {n_pat} patients "
          f"({path}; levels {a.levels}; median fit {np.median(seconds):.1f} s)")
    print(f"{'group':<24}{'parameter':<34}{'n':>5}{'mean':>8}{'SD':>8}{'RMSE':>8}{'max|e|':>8}")
    worst = {}
    for g in sorted(groups, key=lambda s: (s == "all", s)):
        for name in PARAMS:
            e = np.asarray(groups[g].get(name, []), float)
            if not len(e):
                continue
            rmse = float(np.sqrt(np.mean(e ** 2)))
            sd = float(e.std(ddof=1)) if len(e) > 1 else float("nan")
            print(f"{g:<24}{name:<34}{len(e):>5}{e.mean():>8.2f}{sd:>8.2f}{rmse:>8.2f}{np.abs(e).max():>8.2f}")
            if g == "all":
                worst[name] = rmse
        n, same_ends, same_apex = ends[g]
        if n:
            print(f"{g:<24}{'same end vertebrae / apex as truth':<34}{n:>5}{same_ends / n:>8.0%}{same_apex / n:>8.0%}")
    print()
    for name in ("cobb", "kyphosis_T4_T12", "lordosis_L1_L5", "apical_axial_rotation"):
        if name in worst:
            ok = "meets" if worst[name] <= TARGET else "MISSES"
            print(f"{name}: pooled RMSE {worst[name]:.2f} deg ({ok} the {TARGET:.1f} deg target)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
