#!/usr/bin/env python3
"""The image stages on simulated cases, pooled over click draws.

For each system (EOS, the rotating table), spine (normal, scoliotic: Cobb 40°, apical
axial rotation 20°) and patient (seed), a case is simulated once in ``--world`` and
picked by ``--draws`` operators, and each draw is fitted by each method. In the *clinic*
world (the default: realistic anatomy, torso, beam and detector) the operators are the
simulator's own (``simulate_case(operators=N)``: ``points.json`` and
``operators/points-NN.json``, each operator with a bias, noise, slips, corners and centre
errors of their own); in the *clean* world they are :mod:`_redraw`'s (noise, a
per-operator bias, slips) on a case written with its CT. Centre-only draws keep each
operator's body centres alone. The methods:

* ``paper`` — the picked points alone (``--no-image-contours``);
* ``edges`` — the edge-contour stage (``--image-method edges``);
* ``auto`` — the product's default: the edges, then the match where they did not refine;
* ``intensity`` — the intensity match alone;
* ``intensity-ct`` — the intensity match with the case's CT in ``[ct]``;
* ``auto-ct`` — ``auto`` with the case's CT in ``[ct]`` (the match's DRRs from the CT).

In the clinic world the ``-ct`` methods need ``--ct-protocol``: the case's clinical CT,
the one its models were made from, is written beside it (``ct/``) and read through a
copy of its ``case.toml`` with ``[ct]`` (``<case>-with-ct``).

The per-level errors of the relative poses (rx, ry, rz in degrees; tx, ty, tz in mm) are
pooled over patients and draws per region, and printed as RMSE, mean and SD, with the
spread of the per-draw RMSE (min-max), the coverage of ±1.96 reported SDs (``cover%``:
the relative poses per region, and the levels' poses in the fit's parameters), the
share of levels the image stage refined,
the doubtful ones, and the image stage's CPU seconds per level (the stage functions
of :mod:`spinereport.refine` timed with ``time.process_time``, over the levels of the
case), then the same pooled over the systems. ``--clutter S`` (clean world) draws ribs, a
diaphragm, a heart, scatter and noise on the radiographs (:mod:`spinereport.sim.clutter`,
strength ``S``).

usage: benchmarks/matching.py [--world clinic|clean] [--systems eos,conventional]
       [--spines normal,scoliotic] [--patients 1] [--first-seed 2000] [--draws 5]
       [--levels T1-L5] [--pixel-mm MM] [--modes clicks,centres]
       [--methods paper,edges,auto,intensity,intensity-ct,auto-ct] [--clutter 0] [--ct-protocol P] [--work DIR]
       [--json OUT] [--quick] [--calibrate]

``--calibrate`` also prints, per system, method and kind of fit (the references, the
other levels with clicks, from centres alone), the variance factor per component that
would put 95 % of the levels' pose errors within ±1.96 SD before the models' own factor
(``uncertainty.THICK_CT_MODELS_FACTOR``, for models made from a CT of thick slices), and
the coverage with the factors in use.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _draws import pose_error  # noqa: E402
from _redraw import redraw_case  # noqa: E402
from table1 import _draw_points, _with_points  # noqa: E402

REGIONS = ("cervical", "thoracic", "lumbar")
COMPONENTS = ("rx", "ry", "rz", "tx", "ty", "tz")
SPINES = {"normal": dict(mode="phantom"),
          "scoliotic": dict(mode="posture", scoliosis_deg=40.0, axial_rotation_deg=20.0)}


def _case(work: Path, system: str, spine: str, seed: int, levels: str, clutter: float, log) -> Path:
    from spinereport.sim.clutter import clutter_case
    from spinereport.sim.simulate import simulate_case

    base = work / f"{system}-{spine}-{seed}"
    if not (base / "case.toml").is_file():
        t = time.perf_counter()
        simulate_case(base, modality=system, levels=levels, seed=seed, write_ct=True, overwrite=True,
                      **SPINES[spine])
        log(f"simulated {base.name} in {time.perf_counter() - t:.0f} s")
    if clutter > 0:
        cl = work / f"{base.name}-clutter{clutter:g}"
        if not (cl / "case.toml").is_file():
            clutter_case(base, cl, seed=seed, strength=clutter)
        return cl
    return base


def _clinic_case(work: Path, system: str, spine: str, seed: int, levels: str, operators: int, pixel_mm, log,
                 ct_protocol=None) -> Path:
    """A clinic-world case; with ``ct_protocol``, its models made by ``spinereport
    models`` from its clinical CT of that protocol (else the simulator's default)."""
    from spinereport.sim.simulate import simulate_case, simulation_record

    base = work / (f"clinic-{system}-{spine}-{seed}" + (f"-px{pixel_mm:g}" if pixel_mm else "")
                   + (f"-ct-{ct_protocol}" if ct_protocol else ""))
    if simulation_record(base) is None or not (
            operators < 2 or (base / "operators" / f"points-{operators:02d}.json").is_file()):
        t = time.perf_counter()
        extra = dict(models="ct", ct_protocol=ct_protocol, write_ct=True) if ct_protocol else {}
        simulate_case(base, modality=system, levels=levels, seed=seed, world="clinic", operators=operators,
                      pixel_mm=pixel_mm, overwrite=True, **SPINES[spine], **extra)
        log(f"simulated {base.name} in {time.perf_counter() - t:.0f} s")
    return base


def _clinic_case_with_ct(base: Path) -> Path:
    """``base`` seen with its CT in ``[ct]``: a directory of links to its files and a
    ``case.toml`` of its own."""
    d = base.parent / f"{base.name}-with-ct"
    if not (d / "case.toml").is_file():
        d.mkdir(exist_ok=True)
        for f in base.iterdir():
            if f.name != "case.toml" and not (d / f.name).exists():
                (d / f.name).symlink_to(f.resolve())
        _set_toml(d, (base / "case.toml").read_text())
        _with_ct(d, True)
    return d


def _centres_only(raw: dict) -> dict:
    """An operator's picks (points.json's content) with the contour points dropped."""
    return {lv: {v: {"center": p["center"], "contour": []} for v, p in byv.items()} for lv, byv in raw.items()}


class _StageClock:
    """CPU seconds spent in the image stages of :mod:`spinereport.pipeline` (its
    ``refine_with_edges``, ``refine_with_intensity`` and ``polish_unrefined`` wrapped)."""

    NAMES = ("refine_with_edges", "refine_with_intensity", "polish_unrefined")

    def __init__(self):
        import spinereport.pipeline as pl

        self.pl, self.seconds, self._orig = pl, 0.0, {n: getattr(pl, n) for n in self.NAMES}

    def __enter__(self):
        for n, f in self._orig.items():
            setattr(self.pl, n, self._timed(f))
        return self

    def __exit__(self, *exc):
        for n, f in self._orig.items():
            setattr(self.pl, n, f)

    def _timed(self, f):
        def g(*a, **k):
            t = time.process_time()
            try:
                return f(*a, **k)
            finally:
                self.seconds += time.process_time() - t
        return g


def _set_toml(case_dir: Path, text: str) -> None:
    """Replace the draw's case.toml by a new file (it is a hard link to the case's own)."""
    tmp = case_dir / ".case.toml.tmp"
    tmp.write_text(text)
    tmp.replace(case_dir / "case.toml")


def _with_ct(case_dir: Path, on: bool) -> None:
    toml = (case_dir / "case.toml").read_text().split("\n[ct]")[0].rstrip("\n") + "\n"
    if on:
        toml += '\n[ct]\nvolume = "ct/ct.nii.gz"\nlabels = "ct/labels.nii.gz"\n'
    _set_toml(case_dir, toml)


def _options(method: str):
    from spinereport.pipeline import RunOptions

    if method == "paper":
        return RunOptions(report=False, image_contours=False)
    if method in ("edges", "auto"):
        return RunOptions(report=False, image_method=method)
    return RunOptions(report=False, image_method="intensity")


def _draws(args, system, spine, seed, mode, log):
    """``(name, run, case)`` of each draw, ``run(options)`` fitting it (a CaseResult),
    ``case`` the draw's (its true poses, its models' origin)."""
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case
    from spinereport.pipeline import fit_case, run_case

    work = args.work
    if args.world == "clinic":
        base = _clinic_case(work, system, spine, seed, args.levels, args.draws, args.pixel_mm, log,
                            ct_protocol=args.ct_protocol)
        case = read_case(base)
        acq = build_cameras(case)
        with_ct = (read_case(_clinic_case_with_ct(base)) if args.ct_protocol
                   and any(m.endswith("-ct") for m in args.methods) else None)
        for draw in range(1, args.draws + 1):
            raw = _draw_points(base, draw)
            if mode == "centres":
                raw = _centres_only(raw if raw is not None else json.loads((base / "points.json").read_text()))
            c = _with_points(case, raw)
            cc = None if with_ct is None else _with_points(with_ct, raw)

            def run(o, c=c, cc=cc):
                if isinstance(o, tuple):          # a -ct method: the case with [ct]
                    return fit_case(cc, acq, options=o[1])
                return fit_case(c, acq, options=o)
            yield f"{base.name}-{mode}-{draw}", run, c
        return
    base = _case(work, system, spine, seed, args.levels, args.clutter, log)
    for draw in range(args.draws):
        d = redraw_case(base, work / "draws" / f"{base.name}-{mode}-{draw}", draw=draw,
                        centres_only=mode == "centres")

        def run(o, d=d):
            _with_ct(d, o is _CT)
            return run_case(d, options=_options("intensity") if o is _CT else o).result
        yield d.name, run, read_case(d)


_CT = object()          # the options of method intensity-ct: the intensity match with [ct]


def _method_options(args, method: str):
    """What a draw's ``run`` takes for ``method``: in the clean world ``_CT`` for
    intensity-ct; in the clinic world ``("ct", options)`` for a -ct method."""
    if args.world == "clean":
        return _CT if method == "intensity-ct" else _options(method)
    if method.endswith("-ct"):
        return ("ct", _options(method.removesuffix("-ct")))
    return _options(method)


def run_benchmark(args, log=print) -> dict:
    args.work.mkdir(parents=True, exist_ok=True)
    rows = {}
    for system in args.systems:
        for spine in args.spines:
            for seed in range(args.first_seed, args.first_seed + args.patients):
                for mode in args.modes:
                    for name, fit, case in _draws(args, system, spine, seed, mode, log):
                        for method in args.methods:
                            if mode == "centres" and method in ("paper", "edges"):
                                continue
                            if method.endswith("-ct") and (method == "auto-ct" if args.world == "clean"
                                                           else not args.ct_protocol):
                                continue
                            t = time.perf_counter()
                            with _StageClock() as clock:
                                res = fit(_method_options(args, method))
                            dt = time.perf_counter() - t
                            row = {}
                            for key in ((system, spine, mode, method), ("all", spine, mode, method)):
                                row = rows.setdefault(key, {"errors": {r: [] for r in REGIONS}, "per_draw": [],
                                                            "levels": 0, "refined": 0, "doubtful": 0, "failed": 0,
                                                            "match_cpu": [], "wall": [], "stage_cpu": [],
                                                            "z": {r: [] for r in REGIONS}, "z_pose": [],
                                                            "z_stage": [], "z_pose_levels": [], "z_kinds": []})
                                _add(row, res, dt, clock.seconds, case)
                            log(f"{name} {method}: {dt:.0f} s, image stage {clock.seconds:.0f} s CPU; "
                                f"refined {sum(r.image_refined for r in res.levels.values())}/{len(res.levels)}")
    # the pooled rows last
    return {k: rows[k] for k in sorted(rows, key=lambda k: k[0] == "all")}


def _add(row, res, dt, stage_cpu, case) -> None:
    """One draw's result into a row of the table: the relative poses' errors, and the
    errors over their reported SDs (``z``: relative poses per region; ``z_pose``: the
    levels' poses, in the fit's parameters; ``z_stage``: the same over the SDs without
    the models' factor, :func:`spinereport.uncertainty.models_factor`, and ``z_kinds``
    the kind of fit that factor is chosen by)."""
    from spinereport.uncertainty import fit_kind, models_factor

    truth = case.truth
    draw_err = {r: [] for r in REGIONS}
    for region, st in res.regions.items():
        for lv in st.levels:
            e = res.errors.get(lv)
            if e is not None and np.all(np.isfinite(e)):
                row["errors"][region].append(np.asarray(e, float))
                draw_err[region].append(np.asarray(e, float))
                rp = res.relative.get(lv)
                if rp is not None:
                    row["z"][region].append((np.asarray(e, float) / rp.sd).tolist())
    for lv, lr in res.levels.items():
        if lr.status == "ok" and lv in truth:
            z = pose_error(lr.pose, truth[lv]) / lr.pose_sd
            own = np.sqrt(models_factor(case, lv)) if lr.image_refined else 1.0
            row["z_pose"].append(z.tolist())
            row["z_stage"].append((z * own).tolist())
            row["z_pose_levels"].append(lv)
            row["z_kinds"].append(fit_kind(case, lv))
    row["per_draw"].append({r: _rmse(v) for r, v in draw_err.items() if v})
    for lv, lr in res.levels.items():
        row["levels"] += 1
        row["failed"] += lr.status != "ok"
        row["refined"] += bool(lr.image_refined)
        row["doubtful"] += bool(lr.doubtful)
        if lr.image_match is not None and np.isfinite(lr.image_match.seconds):
            row["match_cpu"].append(lr.image_match.seconds)
    row["wall"].append(dt / max(len(res.levels), 1))
    row["stage_cpu"].append(stage_cpu / max(len(res.levels), 1))


def _rmse(E):
    E = np.asarray(E, float).reshape(-1, 6)
    return np.sqrt((E ** 2).mean(0)) if len(E) else np.full(6, np.nan)


def _coverage(z) -> np.ndarray:
    """Per component, the share (%) of errors within ±1.96 of their reported SDs."""
    z = np.asarray(z, float).reshape(-1, 6)
    return 100.0 * np.mean(np.abs(z) < 1.96, axis=0)


def format_rows(rows) -> str:
    out = []
    head = f"{'system':13s}{'spine':10s}{'mode':8s}{'method':13s}{'region':9s}{'':6s}" + "".join(
        f"{c:>7s}" for c in COMPONENTS) + "     n"
    out.append(head)
    for key, row in rows.items():
        system, spine, mode, method = key
        first = True
        for region in REGIONS:
            E = np.asarray(row["errors"][region], float).reshape(-1, 6)
            if not len(E):
                continue
            per = np.array([d[region] for d in row["per_draw"] if region in d])
            for name, vals in (("RMSE", _rmse(E)), ("mean", E.mean(0)), ("SD", E.std(0, ddof=1) if len(E) > 1 else
                                                                          np.full(6, np.nan)),
                               ("min", per.min(0)), ("max", per.max(0))):
                lead = (f"{system:13s}{spine:10s}{mode:8s}{method:13s}" if first else " " * 44)
                out.append(f"{lead}{region if name == 'RMSE' else '':9s}{name:6s}" + "".join(
                    f"{v:7.2f}" for v in vals) + (f"{len(E):6d}" if name == "RMSE" else ""))
                first = False
            if row["z"][region]:
                out.append(" " * 53 + "cover%" + "".join(f"{v:7.1f}" for v in _coverage(row["z"][region])))
        if row["z_pose"]:
            out.append(" " * 44 + f"{'poses':9s}cover%" + "".join(f"{v:7.1f}" for v in _coverage(row["z_pose"]))
                       + f"{len(row['z_pose']):6d}")
        cpu = np.asarray(row["match_cpu"], float)
        out.append(" " * 44 + f"levels {row['levels']}, refined {row['refined']}, doubtful {row['doubtful']}, "
                   f"failed {row['failed']}; image stage CPU per level median {np.median(cpu) if len(cpu) else float('nan'):.2f} s "
                   f"(max {cpu.max() if len(cpu) else float('nan'):.2f}); image stages CPU per level "
                   f"{np.mean(row['stage_cpu']):.2f} s; run wall per level {np.mean(row['wall']):.2f} s")
    return "\n".join(out)


def format_calibration(rows) -> str:
    """The models' variance factors (:data:`spinereport.uncertainty.THICK_CT_MODELS_FACTOR`)
    that the draws call for: per system, method and kind of fit (the references, the
    other levels with clicks, from centres alone), (95th percentile of |error| / SD
    without the models' factor, over 1.96)², over the levels' poses, and the coverage
    with the factors in use."""
    pooled = {}
    for (system, _spine, _mode, method), row in rows.items():
        if system == "all":
            continue
        for kind, zs, zp in zip(row["z_kinds"], row["z_stage"], row["z_pose"]):
            a, b = pooled.setdefault((system, method, kind), ([], []))
            a.append(zs)
            b.append(zp)
    out = ["Models' variance factors for 95 % within ±1.96 SD (the levels' poses), and the coverage now",
           f"{'system':13s}{'method':13s}{'kind':10s}{'n':>6s}" + "".join(f"{c:>7s}" for c in COMPONENTS)]
    for (system, method, kind), (zs, zp) in sorted(pooled.items()):
        f = (np.quantile(np.abs(np.asarray(zs, float)), 0.95, axis=0) / 1.96) ** 2
        out.append(f"{system:13s}{method:13s}{kind:10s}{len(zs):6d}" + "".join(f"{v:7.2f}" for v in f))
        out.append(" " * 36 + "cover%" + "".join(f"{v:7.1f}" for v in _coverage(zp)))
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", choices=("clinic", "clean"), default="clinic",
                    help="the simulated world (clean: the kind world, whose draws come from _redraw)")
    ap.add_argument("--systems", default="eos,conventional")
    ap.add_argument("--spines", default="normal,scoliotic")
    ap.add_argument("--patients", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--levels", default="T1-L5")
    ap.add_argument("--pixel-mm", type=float, default=None, help="clinic world: detector pixel (default the systems')")
    ap.add_argument("--modes", default="clicks,centres")
    ap.add_argument("--methods", default="paper,edges,intensity,intensity-ct")
    ap.add_argument("--clutter", type=float, default=0.0, help="clutter strength (0: none)")
    ap.add_argument("--ct-protocol", default=None,
                    help="clinic world: the models made by `spinereport models` from the case's clinical CT of this "
                         "protocol (thin-0.6, spine-1.0, iso-1.5, chest-2.5, abdomen-3.0)")
    ap.add_argument("--work", type=Path, default=None, help="where the cases are kept (default out/matching-<world>)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="EOS, normal spine, T8-L5, 2 draws (development)")
    ap.add_argument("--calibrate", action="store_true",
                    help="also print the models' variance factors that the draws call for")
    a = ap.parse_args(argv)
    a.work = a.work or ROOT / "out" / f"matching-{a.world}"
    for k in ("systems", "spines", "modes", "methods"):
        setattr(a, k, [x for x in getattr(a, k).split(",") if x])
    if a.quick:
        a.systems, a.spines, a.levels, a.draws = ["eos"], ["normal"], "T8-L5", 2
    rows = run_benchmark(a, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(format_rows(rows))
    if a.calibrate:
        print("\n" + format_calibration(rows))
    if a.json:
        a.json.write_text(json.dumps({" ".join(k): {"errors": {r: np.asarray(v).tolist() for r, v in row["errors"].items()},
                                                    **{x: row[x] for x in ("levels", "refined", "doubtful", "failed")},
                                                    "match_cpu": row["match_cpu"], "stage_cpu": row["stage_cpu"],
                                                    "z": row["z"], "z_pose": row["z_pose"],
                                                    **{x: row[x] for x in ("z_stage", "z_pose_levels", "z_kinds")}}
                                      for k, row in rows.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
