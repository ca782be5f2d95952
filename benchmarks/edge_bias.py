#!/usr/bin/env python
"""Edge shifts at the true poses: how far the image contour stage's edges lie from a
perfect model's outline, by part of the outline.

usage: benchmarks/edge_bias.py [--modality eos|conventional] [--seed 2000] [--levels T8-L2]
                               [--work out/edge-bias]

A clean-world case (``mode="phantom"``) is simulated with the true surfaces as its models
and near-exact picks (60 points per view, 0.001 mm noise), so that the fit to the picked
points alone lands on the truth. The edges are then detected along every level's outline
at its **true** pose (:func:`spinereport.edges.detect_view`, the reference sampled
densely as in a run). With a perfect model every shift would equal the view's offset;
per level and view this prints the median of ``shift − offset`` (mm) over the samples on
each side of the outline (left, right: normals mostly along the image columns; top,
bottom: along the rows), and the share of samples more than 0.3 mm from the offset.
The same detection on a radiograph of the same surfaces as uniform solids (ray lengths
inside the meshes, blurred as the detector blurs; no torso, CT density or noise) shows
what the geometry alone leaves. Then the case is run with the default options and with
the reference's image points capped at the other levels' number, and each level's pose
error (turns about the world axes, deg; translation, mm) is printed.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _draws  # noqa: E402  (puts this tree's package first on the path)


def _sides(e):
    N = e.N / np.linalg.norm(e.N, axis=1)[:, None]
    across = np.abs(N[:, 0]) > np.abs(N[:, 1])
    c = e.P.mean(axis=0)
    return {"left": across & (e.P[:, 0] < c[0]), "right": across & (e.P[:, 0] >= c[0]),
            "top": ~across & (e.P[:, 1] < c[1]), "bottom": ~across & (e.P[:, 1] >= c[1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modality", choices=("eos", "conventional"), default="eos")
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--levels", default="T8-L2")
    ap.add_argument("--work", type=Path, default=ROOT / "out" / "edge-bias")
    a = ap.parse_args(argv)

    from spinereport.calibration import build_cameras
    from spinereport.case import VIEWS, read_case
    from spinereport.edges import EdgeOptions, detect_view
    from spinereport.levels import level_index
    from spinereport.pipeline import RunOptions, fit_case
    from spinereport.sim.simulate import simulate_case

    d = a.work / f"{a.modality}-{a.seed}-{a.levels}"
    if not (d / "case.toml").is_file():
        a.work.mkdir(parents=True, exist_ok=True)
        simulate_case(d, modality=a.modality, levels=a.levels, seed=a.seed, mode="phantom", world="clean",
                      models="true", contour_noise_mm=0.001, n_contour=60, overwrite=True)
    case = read_case(d)
    acq = build_cameras(case)
    truth = case.truth or {lv: m.frame_ct for lv, m in case.models.items()}
    refs = set(case.references.values())
    order = {lv: level_index(lv) for lv in truth}
    print(f"{a.modality}, seed {a.seed}, {a.levels}: true surfaces, edges at the true poses; "
          f"median shift - offset (mm) per side of the outline, samples")
    for v in VIEWS:
        det = detect_view(case.images[v], acq.cameras[v], case.models, truth, case.spacing_mm,
                          levels=list(truth), order=order, dense=refs, options=EdgeOptions())
        offset = float(np.median(np.concatenate([e.delta for e in det.values()])))
        print(f"{v}: offset {offset:+.3f} mm")
        for lv, e in det.items():
            dl = e.delta - offset
            parts = "  ".join(f"{k} {np.median(dl[m]):+.2f} ({m.sum()})" if m.any() else f"{k} -"
                              for k, m in _sides(e).items())
            print(f"  {lv:4s}{' (ref)' if lv in refs else '      '} {parts}   |Δ| > 0.3 mm: "
                  f"{np.mean(np.abs(dl) > 0.3):.0%} of {len(dl)}")
    # the same detection on a radiograph of the same surfaces as uniform solids (each ray's
    # length inside the meshes, the detector's blur; no torso, no CT density, no noise)
    import cv2

    from spinereport.sim import drr

    print("the same on a radiograph of the true surfaces as uniform solids (no torso, CT density or noise)")
    for v in VIEWS:
        img = np.zeros(case.images[v].shape)
        for lv, T in truth.items():
            m = case.models[lv]
            drr.add_mesh(img, acq.cameras[v], m.vertices @ T[:3, :3].T + T[:3, 3], m.faces)
        s_row, s_col = case.spacing_mm
        blur = EdgeOptions().blur_mm               # the detector blur the edge stage assumes
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigmaX=blur / s_col, sigmaY=blur / s_row)
        det = detect_view(img.astype(np.float64), acq.cameras[v], case.models, truth, case.spacing_mm,
                          levels=list(truth), order=order, dense=refs, options=EdgeOptions())
        dl = np.concatenate([e.delta for e in det.values()])
        offset = float(np.median(dl))
        worst = max(abs(float(np.median(e.delta[m] - offset))) for e in det.values()
                    for m in _sides(e).values() if m.any())
        print(f"{v}: offset {offset:+.3f} mm, largest side median {worst:.3f} mm, "
              f"|Δ| > 0.3 mm: {np.mean(np.abs(dl - offset) > 0.3):.1%} of {len(dl)}")
    print("pose error of each level, rx ry rz (deg) / tx ty tz (mm)")
    others = EdgeOptions().max_points
    for name, opt in (("default", RunOptions(report=False)),
                      (f"reference points {others}", RunOptions(report=False, image_reference_points=others)),
                      ("picked points alone", RunOptions(report=False, image_contours=False))):
        res = fit_case(case, acq, options=opt)
        print(f"  {name}:")
        for lv in case.levels:
            r = res.levels[lv]
            if r.status == "ok":
                e = _draws.pose_error(r.pose, truth[lv])
                print(f"    {lv:4s} " + " ".join(f"{x:+.2f}" for x in e[:3]) + " / "
                      + " ".join(f"{x:+.2f}" for x in e[3:]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
