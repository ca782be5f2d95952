#!/usr/bin/env python
"""Calibration of the reported SDs: coverage of ±1.96 SD over click draws, per component.

usage: benchmarks/uncertainty.py [--draws 20] [--patients all] [--levels T1-L5] [--work DIR]
                                 [--pixel-mm MM] [--no-image-contours]
                                 [--image-method METHOD] [--match-references LEVELS|all|none]

The same simulated patients and draws as ``clinical.py`` (``_draws.py``; records are
shared). For every fitted quantity with a truth, the error (estimate − truth) is
compared with its reported SD: the coverage is the fraction of errors within ±1.96 SD
(target 90–98 %), ``rms z`` the root mean square of error / SD (1 when calibrated).
Rows: the absolute poses (``levels.<L>.pose_sd``; turns about the world axes and
translations, split into the levels refined by image contours and the others), the
relative poses (``relative.<L>.*_sd``), and the clinical parameters (per-level angles
and intervertebral angles pooled over levels), each also split by straight and scoliotic
spines.

``--calibrate`` also prints, per component, the variance factor that would put 95 % of
the refined poses' errors within ±1.96 SD of their covariance before their image stage's
factor (``uncertainty.IMAGE_VARIANCE_FACTOR``), per image stage and system, over all
the patients and per group of them (the names' last letter, ``-a``, ``-b``, ...): one
group's factor checked on another is a held-out test of the calibration.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _draws  # noqa: E402

COMP = ("rx", "ry", "rz", "tx", "ty", "tz")
CLINICAL = ("cobb", "kyphosis_T4_T12", "kyphosis_T1_T12", "lordosis_L1_L5", "apical_axial_rotation",
            "plane_of_maximum_curvature.orientation", "plane_of_maximum_curvature.cobb")


def _row(label, pairs):
    a = np.asarray(pairs, float).reshape(-1, 2)
    a = a[np.isfinite(a).all(axis=1) & (a[:, 1] > 0)]
    if not len(a):
        return f"{label:<44}{'-':>6}"
    z = a[:, 0] / a[:, 1]
    cov = np.mean(np.abs(z) < 1.96)
    flag = "" if 0.90 <= cov <= 0.98 else "  <- outside 90-98 %"
    return (f"{label:<44}{len(a):>6}{100 * cov:>9.1f}{np.sqrt(np.mean(z ** 2)):>8.2f}"
            f"{np.median(a[:, 1]):>10.3f}{np.sqrt(np.mean(a[:, 0] ** 2)):>10.3f}{flag}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    _draws.add_arguments(ap)
    ap.add_argument("--draws", type=int, default=20, help="click draws per patient (at least 20)")
    ap.add_argument("--calibrate", action="store_true",
                    help="also print the image stages' variance factors that the draws call for")
    a = ap.parse_args(argv)
    recs = _draws.draws_from_arguments(ap, a)
    rows = defaultdict(list)
    for p, k, rec in recs:
        for lv, r in rec["levels"].items():
            kind = "image-refined" if r["refined"] else "clicks only"
            for i, c in enumerate(COMP):
                rows[f"pose {c} ({kind})"].append((r["err"][i], r["sd"][i]))
                rows[f"pose {c} (all)"].append((r["err"][i], r["sd"][i]))
        for lv, r in rec["relative"].items():
            for i, c in enumerate(COMP):
                rows[f"relative {c}"].append((r["err"][i], r["sd"][i]))
        for name, (deg, sd, err) in rec["clinical"].items():
            parts = name.split(".")
            key = name if name in CLINICAL else (f"{parts[0]}.*.{parts[2]}" if len(parts) == 3 else name)
            rows[key].append((err, sd))
            rows[f"{key} [{p.kind}]"].append((err, sd))
    path = _draws.describe(a)
    n_pat = len({p.name for p, _, _ in recs})
    print(f"Coverage of ±1.96 SD: {len(recs)} fits of {n_pat} patients ({path}; levels {a.levels})")
    print(f"{'component':<44}{'n':>6}{'cover %':>9}{'rms z':>8}{'med SD':>10}{'RMSE':>10}")
    order = ([f"pose {c} (all)" for c in COMP] + [f"pose {c} (clicks only)" for c in COMP]
             + [f"pose {c} (image-refined)" for c in COMP] + [f"relative {c}" for c in COMP]
             + [f"levels.*.{k}" for k in ("coronal", "sagittal", "axial")]
             + [f"intervertebral.*.{k}" for k in ("flexion", "lateral_bending", "axial")]
             + [x for c in CLINICAL for x in (c, f"{c} [normal]", f"{c} [scoliotic]")])
    for key in order:
        if key in rows:
            print(_row(key, rows[key]))
    if a.calibrate:
        _print_calibration(recs)
    return 0


def _stage(rec, level) -> str:
    """The :data:`spinereport.uncertainty.IMAGE_VARIANCE_FACTOR` stage of a level's fit:
    ``reference`` for a match that held some of its edges' turns, else its image method."""
    match = rec.get("fits", {}).get(level, {}).get("match") or {}
    return "reference" if match.get("held_axes") else rec["levels"][level].get("method", "")


def _print_calibration(recs):
    """The image stages' variance factors (``uncertainty.IMAGE_VARIANCE_FACTOR``) that the
    draws call for: per component, (95th percentile of |error| / SD before the factor,
    over 1.96)², over the level poses each stage refined, per system and group of patients."""
    suffixes = sorted({p.name.rsplit("-", 1)[-1] for p, _, _ in recs})
    groups = {"all": tuple(f"-{x}" for x in suffixes), **{f"-{x}": (f"-{x}",) for x in suffixes}}
    print("\nImage stages' variance factors for 95 % within ±1.96 SD (the level poses each refined)")
    print(f"{'stage':<11}{'system':<14}{'patients':<13}{'n':>6}" + "".join(f"{c:>8}" for c in COMP))
    for method in ("edges", "intensity", "reference"):
        for system in ("eos", "conventional"):
            for name, ends in groups.items():
                z = [np.asarray(r["err"]) * np.sqrt(np.asarray(r["scale"])) / np.asarray(r["sd"])
                     for p, _, rec in recs if p.modality == system and p.name.endswith(ends)
                     for lv, r in rec["levels"].items() if _stage(rec, lv) == method and r.get("scale") is not None]
                if not z:
                    continue
                f = (np.quantile(np.abs(np.array(z)), 0.95, axis=0) / 1.96) ** 2
                print(f"{method:<11}{system:<14}{name:<13}{len(z):>6}" + "".join(f"{x:>8.2f}" for x in f))

if __name__ == "__main__":
    raise SystemExit(main())
