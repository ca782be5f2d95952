#!/usr/bin/env python
"""Seconds and D_mean evaluations per vertebra.

usage: python benchmarks/fit_speed.py [--no-image-contours] CASE [CASE ...]

Fits every level of each case on one core (as ``spinereport run`` does) and prints the
median and maximum seconds and evaluations per level, with the model sizes. A level's
seconds include its share of the image contour detection, which runs over all levels
at once; ``wall/level`` is the whole fit's time divided by its levels.

With ``--repeat N`` every case is read and fitted N times (the same poses each time) and
each level's seconds are its least over the N: what the code takes, with less of what
other work on the machine added (the convention of ``timeit``). The first run's median
is printed too.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

# The package of this tree, not whichever is installed (comparing two checkouts).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from spinereport.calibration import build_cameras  # noqa: E402
from spinereport.case import read_case  # noqa: E402
from spinereport.pipeline import RunOptions, fit_case  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="+")
    ap.add_argument("--no-image-contours", action="store_true", help="the paper's method alone")
    ap.add_argument("--repeat", type=int, default=1, help="fit each case this many times; each level's least seconds")
    a = ap.parse_args(argv)
    options = RunOptions(image_contours=not a.no_image_contours, report=False)
    secs, evals, walls, nlev, first = [], [], 0.0, 0, []
    for c in a.cases:
        runs, wall = [], np.inf
        for _ in range(max(1, a.repeat)):
            # read anew each time: nothing a model keeps from one fit (its edge table)
            # may spare the next its work
            case = read_case(c)
            acq = build_cameras(case)
            t0 = time.perf_counter()
            res = fit_case(case, acq, options=options)
            wall = min(wall, time.perf_counter() - t0)
            runs.append(res)
        res = runs[0]
        ok = [lv for lv, r in res.levels.items() if r.status == "ok"]
        faces = [len(case.models[lv].faces) for lv in ok]
        s = [min(r.levels[lv].seconds for r in runs) for lv in ok]
        first += [res.levels[lv].seconds for lv in ok]
        e = [res.levels[lv].evaluations for lv in ok]
        secs += s
        evals += e
        walls += wall
        nlev += len(res.levels)
        print(f"{c}: {len(ok)} levels, {int(np.median(faces))} triangles (median), fit {wall:.1f} s; "
              f"per level median {np.median(s):.2f} s, max {np.max(s):.2f} s, "
              f"median {int(np.median(e))} evaluations; wall/level {wall / len(res.levels):.2f} s")
    least = f" (least of {a.repeat} runs per level; first run {np.median(first):.3f} s)" if a.repeat > 1 else ""
    print(f"\nall: {len(secs)} levels; median {np.median(secs):.3f} s per vertebra{least} "
          f"(max {np.max(secs):.3f} s), median {int(np.median(evals))} evaluations, "
          f"{np.median(np.array(secs) / np.array(evals)) * 1e3:.2f} ms per evaluation; "
          f"wall {walls:.1f} s = {walls / nlev:.3f} s per level")
    return 0


if __name__ == "__main__":
    sys.exit(main())
