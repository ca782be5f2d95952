#!/usr/bin/env python3
"""Table 1 of the paper from simulated phantom cases, beside the paper's values.

For each modality (EOS and the conventional system with rotating table) and each seed, a
phantom case (``mode="phantom"``, the CT's relative positions are the truth) is
simulated and fitted with :func:`spinereport.pipeline.run_case`. The per-level errors
(estimate - truth of the relative pose, ``CaseResult.errors[level]``: rx, ry, rz in
degrees, tx, ty, tz in mm) are **pooled across seeds** per region (cervical C3-C6 against
C7, thoracic T1-T11 against T12, lumbar L1-L4 against L5), and the mean, SD (n - 1) and
RMSE of the pooled errors are printed in the layout of the paper's Table 1, each of ours
followed by the paper's value in brackets.

With ``--ct-protocol P [P ...]`` the models are not the paper's threshold models of a
phantom CT but a clinical case's: each case's clinical CT of protocol P (and bone
``--bone-density``) made by the simulator and turned into models and frames by
``spinereport models`` (``simulate_case(models="ct")``); one table is printed per protocol.

usage: benchmarks/table1.py [--seeds 3] [--first-seed 1000] [--levels C3-L5]
                            [--work out/table1] [--pixel-mm MM] [--json OUT.json]
                            [--no-image-contours]
                            [--ct-protocol P [P ...]] [--bone-density adult]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from spinereport.sim.simulate import simulate_case  # noqa: E402

REGIONS = ("cervical", "thoracic", "lumbar")
STATS = ("mean", "sd", "rmse")
COMPONENTS = ("x (°)", "y (°)", "z (°)", "x (mm)", "y (mm)", "z (mm)")
# Paper, Table 1: region -> modality -> stat -> rx, ry, rz, tx, ty, tz
PAPER = {
    "cervical": {"eos": {"mean": [0.0, 0.5, -0.6, -0.8, 0.1, 0.0], "sd": [0.3, 0.3, 0.4, 0.2, 0.3, 0.2],
                         "rmse": [0.3, 0.5, 0.7, 0.9, 0.3, 0.2]},
                 "conventional": {"mean": [0.1, -0.2, 0.6, 0.4, -0.1, 0.0], "sd": [0.4, 0.4, 0.3, 0.1, 0.3, 0.1],
                                  "rmse": [0.4, 0.4, 0.7, 0.4, 0.3, 0.1]}},
    "thoracic": {"eos": {"mean": [0.1, -0.4, -0.2, 0.7, -0.1, 0.0], "sd": [0.4, 0.5, 0.4, 0.5, 0.3, 0.2],
                         "rmse": [0.4, 0.6, 0.4, 0.9, 0.3, 0.2]},
                 "conventional": {"mean": [-0.5, 0.2, -0.4, -0.5, -1.1, 0.1], "sd": [0.4, 0.6, 1.0, 0.5, 0.5, 0.1],
                                  "rmse": [0.6, 0.6, 1.0, 0.7, 1.2, 0.2]}},
    "lumbar": {"eos": {"mean": [-0.6, 0.2, -0.1, -0.2, -0.6, 0.0], "sd": [0.3, 0.5, 0.4, 0.4, 0.4, 0.2],
                       "rmse": [0.6, 0.5, 0.4, 0.4, 0.7, 0.2]},
               "conventional": {"mean": [-0.4, 0.0, -0.4, -0.1, -1.1, 0.1], "sd": [0.8, 0.4, 1.2, 0.6, 0.5, 0.2],
                                "rmse": [0.8, 0.3, 1.1, 0.5, 1.2, 0.2]}},
}
LABEL = {"eos": "sterEOS", "conventional": "Conv*"}


def pooled_stats(errors: list) -> dict:
    """Mean, SD (n - 1) and RMSE per component of a list of (6,) error arrays."""
    E = np.asarray(errors, dtype=float).reshape(-1, 6)
    E = E[np.isfinite(E).all(axis=1)]
    n = len(E)
    nan = np.full(6, np.nan)
    return {"n": n,
            "mean": E.mean(0) if n else nan,
            "sd": E.std(0, ddof=1) if n > 1 else nan,
            "rmse": np.sqrt((E ** 2).mean(0)) if n else nan}


def region_levels(result, region: str) -> list:
    """The levels of ``region`` in a CaseResult (its members, without the reference)."""
    reg = result.regions.get(region)
    if reg is not None and getattr(reg, "levels", None):
        return list(reg.levels)
    from spinereport.levels import DEFAULT_REFERENCES, REGIONS as LV

    return [lv for lv in LV[region] if lv != DEFAULT_REFERENCES[region] and lv in result.errors]


def run_benchmark(work: Path, *, seeds, levels: str, pixel_mm=None, log=print, image_contours=True,
                  ct_protocol=None, bone_density="adult") -> dict:
    """Simulate and fit every case; return pooled stats region -> modality -> stats.

    With ``ct_protocol``, the cases' models come from ``spinereport models`` on a clinical
    CT of that protocol and ``bone_density``; otherwise the paper's threshold models."""
    ct = {} if ct_protocol is None else dict(models="ct", ct_protocol=ct_protocol, bone_density=bone_density)
    from spinereport.pipeline import RunOptions, run_case

    pooled = {r: {m: [] for m in LABEL} for r in REGIONS}
    timing = []
    for modality in LABEL:
        for seed in seeds:
            case_dir = work / f"{modality}-{seed}"
            if not (case_dir / "case.toml").is_file():
                t = time.perf_counter()
                simulate_case(case_dir, modality=modality, levels=levels, seed=seed, mode="phantom",
                              pixel_mm=pixel_mm, overwrite=True, **ct)
                log(f"simulated {case_dir.name} in {time.perf_counter() - t:.0f} s")
            t = time.perf_counter()
            out = run_case(case_dir, options=RunOptions(image_contours=image_contours, report=False))
            result = getattr(out, "result", out)
            dt = time.perf_counter() - t
            timing.append((case_dir.name, dt))
            failed = [lv for lv, r in result.levels.items() if r.status != "ok"]
            log(f"fitted {case_dir.name} in {dt:.0f} s" + (f"; failed: {failed}" if failed else ""))
            for region in REGIONS:
                for lv in region_levels(result, region):
                    e = result.errors.get(lv)
                    if e is not None:
                        pooled[region][modality].append(np.asarray(e, float))
    return {r: {m: pooled_stats(pooled[r][m]) for m in LABEL} for r in REGIONS}


def format_table(stats: dict) -> str:
    """The paper's Table 1 layout; each cell ``ours [paper]``."""
    w = 13
    head = f"{'':9s}{'':9s}{'':6s}" + "".join(f"{c:>{w}s}" for c in COMPONENTS)
    lines = ["Mean, SD and RMSE of the 6-DOF relative-pose errors: ours [paper]",
             f"{'':24s}{'Rotation':^{3 * w}s}{'Translation':^{3 * w}s}", head]
    for region in REGIONS:
        for m in LABEL:
            s = stats[region][m]
            for k, stat in enumerate(STATS):
                first = f"{region.capitalize() if m == 'eos' and k == 0 else '':9s}"
                second = f"{LABEL[m] if k == 0 else '':9s}"
                cells = "".join(
                    f"{_fmt(s[stat][i]) + ' [' + _fmt(PAPER[region][m][stat][i]) + ']':>{w}s}" for i in range(6))
                lines.append(f"{first}{second}{stat.upper() if stat != 'mean' else 'Mean':6s}{cells}")
            lines.append(f"{'':18s}(n = {s['n']} level errors pooled over seeds)")
    lines.append("*Conv: conventional x-ray system and rotating table.")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "  nan" if not np.isfinite(x) else f"{x:5.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="number of seeds per modality")
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--levels", default="C3-L5")
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "table1",
                    help="where the simulated cases are kept (reused when present)")
    ap.add_argument("--pixel-mm", type=float, default=None, help="detector pixel (default the paper's)")
    ap.add_argument("--json", type=Path, default=None, help="also write the pooled statistics here")
    ap.add_argument("--no-image-contours", action="store_true", help="the paper's method alone")
    ap.add_argument("--ct-protocol", nargs="+", default=None, metavar="P",
                    help="models from spinereport models on a clinical CT of each protocol "
                         "(thin-0.6, spine-1.0, iso-1.5, chest-2.5, abdomen-3.0); a table per protocol")
    ap.add_argument("--bone-density", default="adult", choices=("young", "adult", "osteoporotic"),
                    help="bone of the clinical CTs (with --ct-protocol)")
    a = ap.parse_args(argv)
    if a.seeds < 1:
        ap.error("--seeds must be at least 1")
    from spinereport.sim.volume import CT_PROTOCOLS

    for p in a.ct_protocol or []:
        if p not in CT_PROTOCOLS:
            ap.error(f"--ct-protocol {p!r}: choose from {', '.join(CT_PROTOCOLS)}")
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    out = {}
    for protocol in a.ct_protocol or [None]:
        work = a.work if protocol is None else a.work.with_name(f"{a.work.name}-{protocol}-{a.bone_density}")
        work.mkdir(parents=True, exist_ok=True)
        stats = run_benchmark(work, seeds=seeds, levels=a.levels, pixel_mm=a.pixel_mm,
                              log=lambda m: print(m, file=sys.stderr, flush=True),
                              image_contours=not a.no_image_contours, ct_protocol=protocol,
                              bone_density=a.bone_density)
        if protocol is not None:
            print(f"\nModels from spinereport models on a clinical CT: protocol {protocol}, "
                  f"{a.bone_density} bone")
        print(format_table(stats))
        out[protocol or "threshold"] = {r: {m: {k: (v.tolist() if hasattr(v, "tolist") else v)
                                                for k, v in s.items()} for m, s in ms.items()}
                                        for r, ms in stats.items()}
    if a.json:
        a.json.write_text(json.dumps(out if a.ct_protocol else out["threshold"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
