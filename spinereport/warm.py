"""Compile the hot path's numba kernels into their on-disk cache.

``make setup`` runs ``python -m spinereport.warm`` after installing, so that the first case
a fresh install fits does not pay the ~3 s of compilation. It fits a sphere seen by an EOS
pair and by a pinhole pair, runs the image contour stage on a float32 radiograph and the
intensity match's DRR kernels (every kernel, with the argument types the pipeline uses),
and prints how long that took.
"""
from __future__ import annotations

import time

import numpy as np

__all__ = ["main", "warm_up"]


def _views(cameras, model, pose, spacing):
    from .fitting import ViewData
    from .silhouette import outer_segments

    views = []
    edges, edge_faces = model.edges
    for name, cam in cameras.items():
        seg = outer_segments(cam.project(model.world_vertices(pose)), model.faces, edges, edge_faces)
        pts = seg.mean(axis=1)[:: max(1, len(seg) // 20)][:20]
        views.append(ViewData(name, cam, np.ascontiguousarray(pts), spacing))
    return views


def warm_up() -> list[float]:
    """Fit the test ellipsoid in both geometries; returns the position errors, mm."""
    import trimesh

    from .drr import BoneVolume, Grid, render
    from .edges import detect_view
    from .fitting import fit_vertebra
    from .geometry import EOSView, PinholeView
    from .models import VertebraModel

    t0 = time.perf_counter()
    ball = trimesh.creation.icosphere(subdivisions=4, radius=15.0)
    # an ellipsoid, so that the orientation matters
    model = VertebraModel("L3", np.asarray(ball.vertices, float) * [1.6, 1.0, 0.7],
                          np.asarray(ball.faces, np.int64))
    pose = np.eye(4)
    pose[:3, 3] = [2.0, -3.0, 100.0]
    spacing = (0.35, 0.35)
    eos = {v: EOSView(v, 1300.0, 987.0, 512.0, 2000, spacing) for v in ("frontal", "lateral")}
    # pinholes 1000 mm from the origin along -Y and -X: depth w = y + 1000 (or x + 1000)
    f, cu, cv, d = 2000 / 0.35, 512.0, 1000.0, 1000.0
    pinhole = {"frontal": PinholeView(np.array([[f, cu, 0, cu * d], [0, cv, -f, cv * d], [0, 1, 0, d]])),
               "lateral": PinholeView(np.array([[cu, f, 0, cu * d], [cv, 0, -f, cv * d], [1, 0, 0, d]]))}
    errors = []
    for cams in (eos, pinhole):
        start = pose.copy()
        start[:3, 3] += [1.0, 1.0, -1.0]
        fit = fit_vertebra(model, _views(cams, model, pose, spacing), start)
        errors.append(float(np.linalg.norm(fit.pose[:3, 3] - pose[:3, 3])))
        # the image contour stage's kernels, on a float32 radiograph as cases are read
        image = np.zeros((2000, 1024), np.float32)
        for cam in cams.values():
            detect_view(image, cam, {"L3": model}, {"L3": fit.pose}, spacing)
        # the intensity match's: a mesh's volume, its DRR with and without derivatives
        vol = BoneVolume.from_mesh(model.vertices, model.faces, voxel_mm=1.0, cortex_mm=1.0, cortex_ratio=5.0)
        for cam in cams.values():
            c = cam.project(fit.pose[:3, 3][None])[0]
            grid = Grid.around(c - 40, c + 40, 4.0, image.shape)
            for jac in (False, True):
                render(vol, cam, fit.pose, grid, jacobian=jac)
    print(f"spinereport: numba kernels compiled and cached in {time.perf_counter() - t0:.1f} s "
          f"(test fits within {max(errors):.2f} mm)")
    return errors


def main() -> int:
    warm_up()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
