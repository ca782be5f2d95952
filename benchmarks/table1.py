#!/usr/bin/env python3
"""Table 1 of the paper from simulated patients and several operators' draws each.

For each system (EOS and the conventional system with rotating table) and each patient
(one seed each), a case is simulated once (:func:`spinereport.sim.simulate.simulate_case`,
``mode="phantom"``: the CT's relative positions are the truth) with ``--draws`` sets of
picked points (``points.json`` and ``operators/points-NN.json``): in the clinic world,
so many operators, each with habits of their own; in the clean world, so many draws of
its one operator. Every draw is fitted (:func:`spinereport.pipeline.fit_case`) by the
paper's method alone (``--no-image-contours``) and with the image contours, unless
``--methods`` says otherwise.

With ``--ct-protocol P [P ...]`` the models are not the paper's threshold models of a
phantom CT but a clinical case's: each case's clinical CT of protocol P (and bone
``--bone-density``) made by the simulator and turned into models and frames by
``spinereport models`` (``simulate_case(models="ct")``); one table is printed per protocol.

Per region (cervical C3-C6 against C7, thoracic T1-T11 against T12, lumbar L1-L4 against
L5), system, method and component (rx, ry, rz in degrees, tx, ty, tz in mm), it prints

* the mean, SD (n - 1) and RMSE of the errors pooled over every patient and draw, each
  beside the paper's value in brackets;
* their spread across draws: the statistic of each draw (pooled over the patients),
  as ``±SD`` after the pooled value and the lowest-highest on the next line;
* for the image-contour method, the share of levels the image stage refined.

usage: benchmarks/table1.py [--world clinic|clean] [--patients 3] [--draws 5]
                            [--first-seed 2000] [--levels C3-L5] [--pixel-mm MM]
                            [--methods both|plain|image] [--systems eos,conventional]
                            [--rig RIG] [--visible-mm MM] [--operators-without HABITS] [--reference-points N]
                            [--image-method auto|edges|intensity|edges+intensity] [--match-references LEVELS|all|none]
                            [--work out/table1] [--json OUT.json] [--quick]
                            [--ct-protocol P [P ...]] [--bone-density adult]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from spinereport.sim.simulate import simulate_case, simulation_record  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from _draws import references_arg as _draws_references  # noqa: E402
from _draws import references_text as _references_text  # noqa: E402

REGIONS = ("cervical", "thoracic", "lumbar")
STATS = ("mean", "sd", "rmse")
COMPONENTS = ("x (°)", "y (°)", "z (°)", "x (mm)", "y (mm)", "z (mm)")
METHODS = {"plain": False, "image": True}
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


@dataclass
class Cell:
    """The errors of one region, system and method, by draw; and which levels were refined."""

    by_draw: dict = field(default_factory=dict)        # draw -> list of (6,) errors
    refined: list = field(default_factory=list)        # one bool per level fitted

    def summary(self) -> dict:
        all_e = [e for es in self.by_draw.values() for e in es]
        out = pooled_stats(all_e)
        per = [pooled_stats(es) for _, es in sorted(self.by_draw.items()) if es]
        for st in STATS:
            vals = np.array([p[st] for p in per]) if per else np.zeros((0, 6))
            out[st + "_draws"] = vals
        out["draws"] = len(per)
        out["refined"] = float(np.mean(self.refined)) if self.refined else float("nan")
        return out


def _draw_points(case_dir: Path, draw: int):
    """The picks of draw ``draw`` (1: points.json) as read_case holds them."""
    if draw == 1:
        return None
    return json.loads((case_dir / "operators" / f"points-{draw:02d}.json").read_text())


def _with_points(case, raw):
    """``case`` with its picks replaced by ``raw`` (points.json's content). A level with a
    model keeps no problem of the picks it had: only the new picks' own."""
    from dataclasses import replace

    from spinereport.case import _read_picks

    if raw is None:
        return case
    points, centre_only = {}, set()
    problems = {lv: p for lv, p in case.level_problems.items() if lv not in case.models}
    for lv in case.models:
        picks, problem, few = _read_picks(case, lv, raw.get(lv))
        if picks:
            points[lv] = picks
        if problem:
            problems[lv] = problem
        elif few:
            centre_only.add(lv)
    return replace(case, points=points, level_problems=problems, centre_only=centre_only)


def run_benchmark(work: Path, *, world: str, seeds, draws: int, levels: str, pixel_mm=None,
                  methods=("plain", "image"), systems=("eos", "conventional"), rig=None, log=print,
                  ct_protocol=None, bone_density="adult", visible_mm=None, operators_without=(),
                  run_options=None) -> dict:
    """Simulate, fit every draw of every patient; return region -> system -> method -> summary.

    With ``ct_protocol``, the cases' models come from ``spinereport models`` on a clinical
    CT of that protocol and ``bone_density``; otherwise the paper's threshold models.
    ``visible_mm``: the clinic world's operators' edge, ``operators_without`` the habits
    they are drawn without (``simulate_case``'s).
    ``run_options``: more ``RunOptions`` fields for every fit (a dict)."""
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case
    from spinereport.pipeline import RunOptions, fit_case

    cells = {r: {m: {meth: Cell() for meth in methods} for m in systems} for r in REGIONS}
    for modality in systems:
        for seed in seeds:
            case_dir = work / f"{world}-{modality}-{seed}"
            if simulation_record(case_dir) is None:
                t = time.perf_counter()
                kw = dict(world=world, operators=draws)
                if ct_protocol is not None:
                    kw.update(models="ct", ct_protocol=ct_protocol, bone_density=bone_density)
                if world == "clinic" and modality == "conventional" and rig:
                    kw["rig"] = rig
                if world == "clinic" and visible_mm is not None:
                    kw["visible_mm"] = visible_mm
                if world == "clinic" and operators_without:
                    kw["operators_without"] = tuple(operators_without)
                simulate_case(case_dir, modality=modality, levels=levels, seed=seed, mode="phantom",
                              pixel_mm=pixel_mm, overwrite=True, **kw)
                log(f"simulated {case_dir.name} in {time.perf_counter() - t:.0f} s")
            case = read_case(case_dir)
            acq = build_cameras(case)
            for d in range(1, draws + 1):
                c = _with_points(case, _draw_points(case_dir, d))
                for meth in methods:
                    t = time.perf_counter()
                    result = fit_case(c, acq, options=RunOptions(image_contours=METHODS[meth], report=False,
                                                                 **(run_options or {})))
                    failed = [lv for lv, r in result.levels.items() if r.status != "ok"]
                    log(f"{case_dir.name} draw {d} {meth}: {time.perf_counter() - t:.0f} s"
                        + (f"; failed: {failed}" if failed else ""))
                    for region in REGIONS:
                        cell = cells[region][modality][meth]
                        for lv in region_levels(result, region):
                            e = result.errors.get(lv)
                            if e is not None:
                                cell.by_draw.setdefault(d, []).append(np.asarray(e, float))
                                cell.refined.append(bool(result.levels[lv].image_refined))
    return {r: {m: {meth: cells[r][m][meth].summary() for meth in methods} for m in systems} for r in REGIONS}


def format_table(stats: dict, *, method: str, title: str) -> str:
    """The paper's Table 1 layout for one method: ``ours ±SD over draws [paper]``, and
    the lowest-highest over draws below each statistic."""
    w = 17
    lines = [title, f"{'':24s}{'Rotation':^{3 * w}s}{'Translation':^{3 * w}s}",
             f"{'':9s}{'':9s}{'':6s}" + "".join(f"{c:>{w}s}" for c in COMPONENTS)]
    for region in REGIONS:
        for m in LABEL:
            if m not in stats[region]:
                continue
            s = stats[region][m][method]
            for k, stat in enumerate(STATS):
                first = f"{region.capitalize() if k == 0 else '':9s}"
                second = f"{LABEL[m] if k == 0 else '':9s}"
                per = s[stat + "_draws"]
                cells = []
                for i in range(6):
                    sd = f"±{np.std(per[:, i], ddof=1):.2f}" if len(per) > 1 else ""
                    cells.append(f"{_fmt(s[stat][i])}{sd} [{PAPER[region][m][stat][i]:.1f}]")
                lines.append(f"{first}{second}{stat.upper() if stat != 'mean' else 'Mean':6s}"
                             + "".join(f"{c:>{w}s}" for c in cells))
                if len(per) > 1:
                    rng = "".join(f"{_fmt(per[:, i].min()) + '-' + _fmt(per[:, i].max()):>{w}s}" for i in range(6))
                    lines.append(f"{'':18s}{'draws':6s}{rng}")
            ref = "" if method == "plain" else f"; image stage refined {100 * s['refined']:.0f} % of levels"
            lines.append(f"{'':18s}(n = {s['n']} level errors pooled over {s['draws']} draws{ref})")
    lines.append("*Conv: conventional x-ray system and rotating table. ±: SD of the statistic across draws.")
    return "\n".join(lines)


def _fmt(x) -> str:
    return " nan" if not np.isfinite(x) else f"{x:.2f}"


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", choices=("clinic", "clean"), default="clinic",
                    help="the simulated world (clean: the kind world of before, for comparison)")
    ap.add_argument("--patients", type=int, default=3, help="simulated patients (seeds) per system")
    ap.add_argument("--draws", type=int, default=5, help="operators' click draws per patient (at least 1)")
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--levels", default="C3-L5")
    ap.add_argument("--pixel-mm", type=float, default=None, help="detector pixel (default the paper's)")
    ap.add_argument("--methods", choices=("both", "plain", "image"), default="both",
                    help="plain: the paper's method (--no-image-contours); image: with image contours")
    ap.add_argument("--systems", default="eos,conventional", help="comma-separated: eos, conventional")
    ap.add_argument("--rig", default=None, help="clinic world: the rotating table's marker rig")
    ap.add_argument("--reference-points", type=int, default=None,
                    help="most image contour points per view of a reference vertebra "
                         "(RunOptions.image_reference_points; default the run's)")
    ap.add_argument("--visible-mm", type=float, default=None,
                    help="clinic world: the shadow (mm of bone) the operators see as a vertebra's edge "
                         "(default the simulator's, spinereport.sim.operator.VISIBLE_MM)")
    ap.add_argument("--operators-without", default="", metavar="HABITS",
                    help="clinic world: the operators drawn without these habits (comma-separated: "
                         "bias, slips, corners, centres), to measure what each costs")
    ap.add_argument("--work", type=Path, default=None,
                    help="where the simulated cases are kept and reused (a case written by another SIM_VERSION is "
                         "simulated again; default out/table1-<world>)")
    ap.add_argument("--json", type=Path, default=None, help="also write the statistics here")
    ap.add_argument("--ct-protocol", nargs="+", default=None, metavar="P",
                    help="models from spinereport models on a clinical CT of each protocol "
                         "(thin-0.6, spine-1.0, iso-1.5, chest-2.5, abdomen-3.0); a table per protocol")
    ap.add_argument("--bone-density", default="adult", choices=("young", "adult", "osteoporotic"),
                    help="bone of the clinical CTs (with --ct-protocol)")
    ap.add_argument("--image-method", default=None, choices=("auto", "edges", "intensity", "edges+intensity"),
                    help="the image stage of the image method (RunOptions.image_method; default the run's)")
    ap.add_argument("--match-references", default=None, type=_draws_references, metavar="LEVELS|all|none",
                    help="under auto, the references matched after their edges (comma-separated levels, all or "
                         "none; RunOptions.image_match_references; default the run's, T12 and L5)")
    ap.add_argument("--quick", action="store_true",
                    help="for development: one patient, two draws, T10-L5 at 0.5 mm")
    a = ap.parse_args(argv)
    if a.quick:
        a.patients, a.draws, a.levels = 1, 2, "T10-L5"
        a.pixel_mm = a.pixel_mm or 0.5
    if a.patients < 1 or a.draws < 1:
        ap.error("--patients and --draws must be at least 1")
    systems = tuple(x.strip() for x in a.systems.split(",") if x.strip())
    if not systems or set(systems) - set(LABEL):
        ap.error(f"--systems takes eos and/or conventional, got {a.systems!r}")
    methods = ("plain", "image") if a.methods == "both" else (a.methods,)
    from spinereport.sim.volume import CT_PROTOCOLS

    for p in a.ct_protocol or []:
        if p not in CT_PROTOCOLS:
            ap.error(f"--ct-protocol {p!r}: choose from {', '.join(CT_PROTOCOLS)}")
    from spinereport.sim.operator import check_habits

    try:
        without = check_habits(x.strip() for x in a.operators_without.split(",") if x.strip())
    except ValueError as e:
        ap.error(f"--operators-without: {e}")
    if without and a.world != "clinic":
        ap.error("--operators-without belongs to the clinic world")
    seeds = list(range(a.first_seed, a.first_seed + a.patients))
    run_options = {}
    if a.reference_points is not None:
        run_options["image_reference_points"] = a.reference_points
    if a.image_method is not None:
        run_options["image_method"] = a.image_method
    if a.match_references is not None:
        run_options["image_match_references"] = a.match_references
    t0 = time.perf_counter()
    out = {}
    for protocol in a.ct_protocol or [None]:
        work = a.work or ROOT / "out" / (f"table1-{a.world}" + ("-quick" if a.quick else ""))
        if protocol is not None:
            work = work.with_name(f"{work.name}-{protocol}-{a.bone_density}")
        if a.visible_mm is not None:
            work = work.with_name(f"{work.name}-visible-{a.visible_mm:g}")
        if without:
            work = work.with_name(f"{work.name}-without-{'-'.join(without)}")
        work.mkdir(parents=True, exist_ok=True)
        stats = run_benchmark(work, world=a.world, seeds=seeds, draws=a.draws, levels=a.levels,
                              pixel_mm=a.pixel_mm, methods=methods, systems=systems, rig=a.rig,
                              log=lambda m: print(m, file=sys.stderr, flush=True),
                              ct_protocol=protocol, bone_density=a.bone_density, visible_mm=a.visible_mm,
                              operators_without=without,
                              run_options=run_options)
        models = ("the paper's threshold models" if protocol is None else
                  f"models from spinereport models on a clinical CT ({protocol}, {a.bone_density} bone)")
        vis = f", operators' edge at {a.visible_mm:g} mm of bone" if a.visible_mm is not None else ""
        if without:
            vis += f", operators without {', '.join(without)}"
        if a.reference_points is not None:
            vis += f", references' image points at most {a.reference_points}"
        if a.image_method is not None:
            vis += f", image stage {a.image_method}"
        if a.match_references is not None:
            vis += f", references matched: {_references_text(a.match_references)}"
        head = (f"world {a.world}{vis}: {a.patients} patient(s) x {a.draws} draw(s) per system, "
                f"seeds {seeds[0]}-{seeds[-1]}, "
                f"levels {a.levels}, pixel {str(a.pixel_mm) + ' mm' if a.pixel_mm else 'the paper' + chr(39) + 's'}, "
                f"{models}")
        for meth in methods:
            name = ("the paper's method (--no-image-contours)" if meth == "plain" else "with image contours")
            print(format_table(stats, method=meth, title=f"{head}\nMean, SD and RMSE of the 6-DOF relative-pose "
                                                           f"errors, {name}: ours ±draws [paper]"))
            print()
        out[protocol or "threshold"] = stats
    print(f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if a.json:
        doc = {"world": a.world, "seeds": seeds, "draws": a.draws, "levels": a.levels, "pixel_mm": a.pixel_mm}
        if a.ct_protocol:
            doc.update(bone_density=a.bone_density, stats_by_protocol=out)
        else:
            doc["stats"] = out["threshold"]
        a.json.write_text(json.dumps(_jsonable(doc), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
