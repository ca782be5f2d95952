"""Click draws for the benchmarks (clean world): the same simulated case picked again by another operator.

:func:`redraw_case` writes a copy of a simulated case (every file hard-linked but
``points.json``) whose picks are drawn anew from the simulation's true surfaces and
poses (``simulation.json``): about ``n_contour`` contour points per view on the true
outline with isotropic noise (``noise_mm`` RMS), an operator's bias (the whole outline
picked ``bias_mm`` outside, or inside when negative, drawn per draw from
``±bias_range_mm``), occasional slips (``slip_rate`` of the points moved 2-4 mm), and
body centres with ``centre_noise_mm`` SD per image axis. ``centres_only=True`` keeps the
centres and drops every contour point (centre-only mode).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = ["redraw_case"]


def _link_tree(src: Path, dst: Path, skip=()):
    dst.mkdir(parents=True)
    for p in src.rglob("*"):
        rel = p.relative_to(src)
        if str(rel) in skip:
            continue
        if p.is_dir():
            (dst / rel).mkdir(exist_ok=True)
        else:
            try:
                os.link(p, dst / rel)
            except OSError:
                shutil.copy2(p, dst / rel)


def redraw_case(case_dir, out_dir, *, draw: int, noise_mm: float = 0.5, bias_range_mm: float = 0.5,
                slip_rate: float = 1 / 40, centre_noise_mm: float = 2.0, n_contour: int = 20,
                centres_only: bool = False) -> Path:
    """Write ``out_dir``: ``case_dir`` with picks of draw number ``draw`` (see the module
    docstring). The picks are drawn through the simulation's true cameras."""
    from spinereport.geometry import EOSView, PinholeView
    from spinereport.models import mesh_edges
    from spinereport.sim.operator import outline_points
    from spinereport.sim.simulate import _anatomy

    src, dst = Path(case_dir), Path(out_dir)
    sim = json.loads((src / "simulation.json").read_text())
    rec = sim["recipe"]
    if dst.exists():
        shutil.rmtree(dst)
    _link_tree(src, dst, skip=("points.json",))
    verts = _anatomy(rec["levels"], rec["anatomy"])
    H, W = sim["image_shape"]
    toml = (src / "case.toml").read_text()
    import tomllib

    cfg = tomllib.loads(toml)
    spacing = tuple(cfg["images"]["pixel_spacing_mm"])
    if rec["modality"] == "eos":
        e = cfg["eos"]
        cams = {v: EOSView(v, e["source_to_detector_mm"], e["source_to_isocenter_mm"], (W - 1) / 2, H, spacing)
                for v in ("frontal", "lateral")}
    else:
        cams = {v: PinholeView(np.array(sim["cameras"][v]["P"])) for v in ("frontal", "lateral")}
    rng = np.random.default_rng([int(rec["seed"]), 7919, int(draw)])
    bias = rng.uniform(-bias_range_mm, bias_range_mm)
    mm = np.array([spacing[1], spacing[0]])
    points = {}
    for lv in rec["levels"]:
        v = verts[lv]
        Wp = np.array(sim["anatomical_pose_world"][lv])
        Vw = v.vertices @ Wp[:3, :3].T + Wp[:3, 3]
        e = mesh_edges(v.faces)
        points[lv] = {}
        for view, cam in cams.items():
            uv = cam.project(Vw)
            dense = outline_points(uv, v.faces, edges=e)
            if centres_only:
                cont = np.zeros((0, 2))
            else:
                chosen = [int(rng.integers(len(dense)))]
                d = np.linalg.norm(dense - dense[chosen[0]], axis=1)
                for _ in range(n_contour - 1):
                    k = int(np.argmax(d))
                    chosen.append(k)
                    d = np.minimum(d, np.linalg.norm(dense - dense[k], axis=1))
                pts = dense[chosen] * mm
                centre = dense.mean(0) * mm
                out = pts - centre
                out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
                pts = pts + bias * out + rng.normal(0.0, noise_mm / np.sqrt(2.0), pts.shape)
                slips = rng.random(len(pts)) < slip_rate
                ang = rng.uniform(0, 2 * np.pi, slips.sum())
                pts[slips] += rng.uniform(2.0, 4.0, slips.sum())[:, None] * np.c_[np.cos(ang), np.sin(ang)]
                cont = pts / mm
                cont = np.clip(cont, [0, 0], [W - 1, H - 1])
            c = cam.project(Wp[:3, 3][None])[0] + rng.normal(0.0, centre_noise_mm, 2) / mm
            points[lv][view] = {"center": [float(x) for x in c], "contour": [[float(a), float(b)] for a, b in cont]}
    (dst / "points.json").write_text(json.dumps(points))
    return dst
