#!/usr/bin/env python
"""Coverage of a Cobb angle's SD (``spinereport.clinical``) on simulated coronal tilts.

usage: benchmarks/cobb_sd.py [--spines 1000] [--draws 400]

The SD of a maximum over pairs of noisy tilts is taken from draws about the estimate,
with the bias term ``clinical.MAXIMUM_BIAS_FACTOR`` times the draws' mean excess over the
estimate. Here the tilts alone are simulated (no poses, no fits): per spine, true tilts
(straight: all 0°; uneven: a random walk of 1° steps; curve: a 20° arc), estimates with
errors of SD σ (each level's σ drawn within ±30 %), and the SD from draws of the
estimate with the same σ; printed, the fraction of spines whose Cobb error lies within
±1.96 SD, for the factor in use and for 2 (target 90–98 %).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # the package of this tree


def _cobb(t):
    """The largest difference of tilts between any two levels (deg), over the last axis."""
    return t.max(axis=-1) - t.min(axis=-1)


def coverage(kind: str, n: int, sigma: float, factors, *, spines: int, draws: int, rng) -> list[float]:
    hits = np.zeros(len(factors))
    for _ in range(spines):
        if kind == "straight":
            truth = np.zeros(n)
        elif kind == "uneven":
            truth = np.cumsum(rng.normal(0.0, 1.0, n))
        else:
            truth = 20.0 * np.sin(np.linspace(0.0, np.pi, n))
        s = sigma * rng.uniform(0.7, 1.3, n)
        est = truth + rng.normal(0.0, s)
        err = _cobb(est) - _cobb(truth)
        x = _cobb(est + rng.normal(0.0, s, (draws, n))) - _cobb(est)
        for i, m in enumerate(factors):
            hits[i] += abs(err) < 1.96 * np.sqrt(np.var(x, ddof=1) + (m * x.mean()) ** 2)
    return list(100.0 * hits / spines)


def main(argv=None) -> int:
    from spinereport.clinical import MAXIMUM_BIAS_FACTOR

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spines", type=int, default=1000)
    ap.add_argument("--draws", type=int, default=400)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(1)
    factors = (MAXIMUM_BIAS_FACTOR, 2.0)
    print(f"Coverage (%) of ±1.96 SD, bias factor {MAXIMUM_BIAS_FACTOR:.3f} / 2; {a.spines} spines each")
    print(f"{'levels':>6} {'SD °':>5} {'straight':>14} {'uneven':>14} {'curve':>14}")
    for n in (5, 12, 17, 24):
        for sigma in (0.1, 0.3, 1.0):
            cells = [coverage(k, n, sigma, factors, spines=a.spines, draws=a.draws, rng=rng)
                     for k in ("straight", "uneven", "curve")]
            print(f"{n:>6} {sigma:>5} " + " ".join(f"{c[0]:>6.1f} / {c[1]:>5.1f}" for c in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
