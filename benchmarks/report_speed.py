"""Report generation speed, memory and PDF size for a 24-level EOS case.

Usage::

    PYOPENGL_PLATFORM=osmesa .venv/bin/python benchmarks/report_speed.py [--out DIR] [--repeat N]
    PYOPENGL_PLATFORM=osmesa .venv/bin/python benchmarks/report_speed.py --case CASE_DIR

Without ``--case`` it synthesises a case in memory: copies of the mean lumbar shapes L2–L5
that ship in the package (``spinereport.sim.anatomy.mean_lumbar_vertebrae``, scaled down
cranially) placed along a spine
with a kyphosis and a lordosis, C1 to L5, on a full-size EOS pair (1904 × 5432 px, 0.1786
mm) of blank-ish noise; contour points sampled on the true outlines; the "fit" is the
truth moved slightly. With ``--case`` it reads a case that has a truth.json (e.g. a
simulated demo case under ``cases/``) and does the same with its truth.

Printed: seconds of ``write_report`` (each repeat), peak resident memory of the process
(``ru_maxrss``: an upper bound, it includes building the case), and the PDF's size.
Targets (issue #4): ≤ 15 s, ≤ 1.5 GB, ≤ 15 MB.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))       # report_helpers: results from poses
sys.path.insert(0, str(HERE.parent))                # the package of this tree, not an installed one

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402


def synthetic_case(*, seed: int = 0):
    """A 24-level EOS Case and Acquisition (in memory), with truth and picks."""
    from spinereport.calibration import build_cameras
    from spinereport.case import VIEWS, Case, Picks
    from spinereport.levels import LEVELS
    from spinereport.models import VertebraModel
    from spinereport.silhouette import outer_segments

    rng = np.random.default_rng(seed)
    from spinereport.sim.anatomy import mean_lumbar_vertebrae

    src = mean_lumbar_vertebrae()
    H, W, s = 5432, 1904, 0.1786
    eos = {"source_to_detector_mm": 1300.0, "source_to_isocenter_mm": 987.0,
           "frontal_center_column": (W - 1) / 2, "lateral_center_column": (W - 1) / 2}
    img = rng.normal(30000, 1500, (H, W)).astype(np.float32)
    img[:, : W // 6] = 500
    img[:, -W // 6:] = 500
    images = {v: img for v in VIEWS}
    case = Case(root=Path("/nonexistent/benchmark-24"), name="benchmark-24", modality="eos",
                spacing_mm=(s, s), images=images,
                image_files={v: Path(f"{v}.png") for v in VIEWS}, eos=eos)
    acq = build_cameras(case)
    donors = ["L2", "L3", "L4", "L5"]
    z = 120.0
    for i, lv in enumerate(LEVELS):
        scale = 0.45 + 0.55 * i / 23
        donor = src[donors[i % 4]]
        model = VertebraModel(lv, donor.vertices * scale, donor.faces, np.eye(4))
        # kyphosis (thoracic) and lordosis (lumbar) as a sagittal angle; a small scoliosis
        t = i / 23
        sag = 25 * np.sin(2 * np.pi * (t - 0.1)) + rng.normal(0, 1.5)
        cor = 6 * np.sin(np.pi * t) + rng.normal(0, 1.5)
        R = Rotation.from_euler("XYZ", [sag, cor, rng.normal(0, 3)], degrees=True).as_matrix()
        height = 26.0 * scale + 8.0
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [12 * np.sin(np.pi * t), 30 * np.cos(np.pi * (t + 0.1)), 0.0]
        z_here = 820.0 - z
        T[2, 3] = z_here
        z += height
        case.models[lv] = model
        case.truth[lv] = T
        picks = {}
        e, ef = model.edges
        for v in VIEWS:
            cam = acq.cameras[v]
            seg = outer_segments(cam.project(model.world_vertices(T)), model.faces, e, ef, up=2)
            L = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
            k = rng.choice(len(seg), 20, p=L / L.sum())
            pts = seg[k, 0] + rng.uniform(0, 1, (20, 1)) * (seg[k, 1] - seg[k, 0])
            c = cam.project(T[:3, 3][None])[0]
            picks[v] = Picks(c + rng.normal(0, 2, 2), pts + rng.normal(0, 1, pts.shape))
        case.points[lv] = picks
    return case, acq


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", help="a case directory with a truth.json (default: synthesise 24 levels)")
    p.add_argument("--out", help="keep the report here (default: a temporary directory)")
    p.add_argument("--repeat", type=int, default=1)
    a = p.parse_args(argv)

    from report_helpers import truth_result

    from spinereport.report import write_report

    t0 = time.perf_counter()
    if a.case:
        from spinereport.calibration import build_cameras
        from spinereport.case import read_case

        case = read_case(a.case)
        acq = build_cameras(case)
    else:
        case, acq = synthetic_case()
    result = truth_result(case, acq)
    print(f"case {case.name}: {len(case.levels)} levels, images "
          f"{ {v: im.shape[::-1] for v, im in case.images.items()} }, built in {time.perf_counter() - t0:.1f} s")
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    times, cpu = [], []
    for _ in range(a.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(a.out) if a.out else Path(tmp)
            out.mkdir(parents=True, exist_ok=True)
            t, c = time.perf_counter(), time.process_time()
            paths = write_report(case, acq, result, out)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            pdf_mb = paths["pdf"].stat().st_size / 1e6
            total_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
            n_fig = len(paths["figures"])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"write_report: {', '.join(f'{t:.1f}' for t in times)} s wall, "
          f"{', '.join(f'{t:.1f}' for t in cpu)} s CPU (target <= 15 s; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    print(f"peak RSS: {peak:.0f} MB (before the report: {rss_before:.0f} MB; target <= 1500 MB)")
    print(f"report.pdf: {pdf_mb:.1f} MB (target <= 15 MB); {n_fig} figures; output dir {total_mb:.1f} MB")
    if a.out:
        print(f"written to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
