#!/usr/bin/env python3
"""Figures of ``spinereport models``: a real CT, simulated clinical CTs, and fits.

``real [PATH]``
    The real T12 of ``tests/data/real-ct-t12`` (or PATH: a CT ``ct.nii.gz`` and its
    ``vertebrae_<LEVEL>.nii.gz`` masks): for each surface mode, the model's pieces, its
    volume against the label's, the distance of its outer surface to the bone's edge
    where the CT shows it (median over the surface; the edge fitted along each normal as
    ``auto`` fits it, and the half-maximum crossing for reference), and where its body
    centre lies (inside the body part, and how far in front of the label's centroid).
``real-thick [PATH]``
    The same CT resampled to thick slices (``--slices``, mm, from ``--phases`` mm): each
    level's anatomical Z, from its surface alone and as ``spinereport models`` gives it,
    against the Z built from the CT as it is (no truth on a real CT: the thinner CT is
    the reference).
``sim``
    Simulated clinical CTs over protocols × bone densities (``spinereport simulate
    --models true --write-ct``, then ``spinereport models`` on the CT written): per
    level, the median distance of the model's surface to the true surface, the body
    centre's error and the anatomical axes' errors (largest of X, Y, Z), against the
    simulator's truth (``models/`` and ``frames.json`` of the case).
``fits``
    The same cases fitted (``spinereport run``) twice on the same radiographs and clicks:
    with the true surfaces (and true frames), and with the models and frames of
    ``spinereport models``; pooled RMSE of the relative-pose errors over levels and seeds
    (click draws), and their difference.

usage:
  benchmarks/ct_models.py real [PATH]
  benchmarks/ct_models.py real-thick [PATH] [--slices 2.5 3.0] [--phases 0 1]
  benchmarks/ct_models.py sim  [--protocols P ...] [--densities D ...] [--levels T12-L2] [--seed 1]
                               [--modes auto ...] [--work out/ct_models]
  benchmarks/ct_models.py fits [--protocols P ...] [--densities D ...] [--levels T11-L5] [--seeds 3]
                               [--first-seed 2000] [--modality eos] [--work out/ct_models]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from spinereport import _ctedges as edges  # noqa: E402
from spinereport import ctmodels  # noqa: E402
from spinereport.axes import axis_angles_deg  # noqa: E402
from spinereport.clinical import level_angles  # noqa: E402
from spinereport.ctsurface import SURFACE_MODES, _vertex_normals  # noqa: E402
from spinereport.models import body_part, load_mesh  # noqa: E402
from spinereport.sim.volume import BONE_DENSITIES, CT_PROTOCOLS  # noqa: E402

COMPONENTS = ("rx", "ry", "rz", "tx", "ty", "tz")


def log(msg):
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------ real

def half_maximum_offsets(hu, A, V, N, reach=4.0):
    """Where each profile crosses half-way between its peak inside and its floor outside
    (the usual 'half-maximum' edge), mm along the normal; NaN where none."""
    t = np.arange(-reach, reach + 1e-9, 0.15)
    p = edges.sample_profiles(hu, A, V, N, t)
    out = np.full(len(V), np.nan)
    for i, row in enumerate(p):
        k = int(np.argmax(row[: len(t) // 2 + 10]))
        level = (row[k] + row[k:].min()) / 2
        below = np.flatnonzero(row[k:] < level)
        if len(below):
            j = k + below[0]
            out[i] = t[j - 1] + (row[j - 1] - level) / (row[j - 1] - row[j]) * (t[j] - t[j - 1])
    return out


def real(path: Path) -> None:
    hu, A = ctmodels.read_ct(path / "ct.nii.gz")
    seg = ctmodels.read_segmentation(path, hu.shape, A)
    print(f"real CT {path}: {hu.shape}, voxel {np.round(np.sqrt((A[:3, :3] ** 2).sum(0)), 3).tolist()} mm")
    for lv, mask in seg.vertebrae.items():
        inside = hu[mask]
        print(f"{lv}: label {mask.sum()} voxels; HU inside: 5 % {np.percentile(inside, 5):.0f}, "
              f"median {np.median(inside):.0f}, 95 % {np.percentile(inside, 95):.0f}")
        centroid = A[:3, :3] @ np.argwhere(mask).mean(0) + A[:3, 3]
        print(f"  {'surface':10s}{'pieces':>7s}{'vol/label':>10s}{'edge seen':>10s}{'|to edge|':>10s}"
              f"{'signed':>8s}{'|to half-max|':>14s}{'centre in body':>15s}{'in front (mm)':>14s}{'s':>6s}")
        for mode in SURFACE_MODES:
            t0 = time.perf_counter()
            b = ctmodels.build_level(hu, A, mask, lv, others=seg.others,
                                     options=ctmodels.ModelsOptions(surface=mode))
            dt = time.perf_counter() - t0
            if b.status != "ok":
                print(f"  {mode:10s}{'-':>7s}{b.checks.volume_ratio:10.3f}  failed: {b.reason}")
                continue
            import trimesh

            pieces = len(trimesh.Trimesh(b.vertices, b.faces).split(only_watertight=False))
            if b.checks.surface_pieces_dropped:
                pieces = f"1/{1 + b.checks.surface_pieces_dropped}"
            V, N = b.vertices, _vertex_normals(b.vertices, b.faces)
            off, w, _ = edges.edge_offsets(hu, A, V, N, max_shift_voxels=1.5, others=seg.others,
                                           max_profiles=4000)
            seen = w > 0
            half = half_maximum_offsets(hu, A, V[seen], N[seen])
            body = body_part(b.vertices, b.faces)
            c = b.frame[:3, 3]
            k = np.rint(np.linalg.solve(body.index_to_model, np.r_[c, 1.0])[:3]).astype(int)
            in_body = bool(body.part[tuple(np.clip(k, 0, np.array(body.part.shape) - 1))])
            front = float((c - centroid) @ (b.anatomical[:3, 1] if np.isfinite(b.anatomical).all()
                                            else np.array([0.0, 1.0, 0.0])))
            print(f"  {mode:10s}{pieces:>7}{b.checks.volume_ratio:10.3f}{seen.sum() / max(np.isfinite(off).sum(), 1):10.2f}"
                  f"{np.median(np.abs(off[seen])):10.2f}{np.median(off[seen]):+8.2f}"
                  f"{np.nanmedian(np.abs(half)):14.2f}{str(in_body):>15s}{front:14.1f}{dt:6.1f}")
        print(f"  (pieces: kept/meshed; edge: the blurred-edge fit along each normal, within 1.5 voxels; 'edge seen': share of "
              f"the fitted normals where the CT shows it; the label is cut by the CT's "
              f"{'/'.join(ctmodels.border_sides(mask, A)) or 'no'} border)")


# ------------------------------------------------------------------ simulated CTs

def simulate(work: Path, *, protocol, density, levels, seed, modality="eos", pixel_mm=2.0):
    """A simulated case with the true surfaces as models and the clinical CT written."""
    from spinereport.sim.simulate import simulate_case

    case = work / f"{'fit' if pixel_mm is None else 'sim'}-{modality}-{protocol}-{density}-{seed}"
    if not (case / "ct" / "labels.nii.gz").is_file():
        t = time.perf_counter()
        simulate_case(case, modality=modality, levels=levels, seed=seed, mode="phantom", models="true",
                      ct_protocol=protocol, bone_density=density, write_ct=True, pixel_mm=pixel_mm,
                      overwrite=True)
        log(f"simulated {case.name} in {time.perf_counter() - t:.0f} s")
    return case


def signed_surface_distances(V, Vt, Ft):
    """Distance (mm) of points ``V`` to the true surface, + outside it (point-to-plane
    near it, the nearest sample's side beyond 1 mm)."""
    import trimesh
    from scipy.spatial import cKDTree

    m = trimesh.Trimesh(Vt, Ft, process=False)
    pts, fi = trimesh.sample.sample_surface(m, 300000, seed=0)
    d, i = cKDTree(pts).query(V)
    side = ((V - pts[i]) * m.face_normals[fi][i]).sum(1)
    return np.where(d < 1.0, side, np.copysign(d, side))


def surface_distances(V, Vt, Ft):
    """|distance| (mm) of points ``V`` to the true surface (point-to-plane near it)."""
    return np.abs(signed_surface_distances(V, Vt, Ft))


def sim(work: Path, *, protocols, densities, levels, seed, modes) -> None:
    print(f"simulated clinical CTs, levels {levels}, seed {seed}: model surface to the true surface "
          f"(median over the model's vertices), body centre error, largest axis error")
    print("(up, down: signed median distance, + outside, of the model's vertices whose normal looks up or "
          "down the slice axis, |n_z| > 0.7; far: share of those more than 0.8 mm outside; sag, cor: the "
          "anatomical frame's sagittal and coronal tilt in the CT, built - true, deg)")
    print(f"{'protocol':12s}{'bone':14s}{'surface':9s}{'level':6s}{'|surf| med':>11s}{'p90':>6s}{'centre':>8s}"
          f"{'axes':>7s}{'vol/true':>9s}{'s':>6s}{'up':>7s}{'far':>5s}{'down':>7s}{'far':>5s}{'sag':>7s}{'cor':>7s}")
    pooled, tilts = {}, {}
    for protocol in protocols:
        for density in densities:
            case = simulate(work, protocol=protocol, density=density, levels=levels, seed=seed)
            frames = json.loads((case / "frames.json").read_text())
            for mode in modes:
                out = case / f"models-{mode}"
                t = time.perf_counter()
                built = ctmodels.build_models(case / "ct" / "ct.nii.gz", case / "ct" / "labels.nii.gz", out,
                                              options=ctmodels.ModelsOptions(surface=mode))
                dt = (time.perf_counter() - t) / max(len(built), 1)
                for lv, b in built.items():
                    Vt, Ft = load_mesh(case / "models" / f"{lv}.stl")
                    if b.status != "ok":
                        print(f"{protocol:12s}{density:14s}{mode:9s}{lv:6s} failed: {b.reason}")
                        continue
                    sd = signed_surface_distances(b.vertices, Vt, Ft)
                    d = np.abs(sd)
                    nz = _vertex_normals(b.vertices, b.faces)[:, 2]
                    faces_z = []
                    for sel in (nz > 0.7, nz < -0.7):
                        faces_z += [np.median(sd[sel]), np.mean(sd[sel] > 0.8)] if sel.any() else [np.nan, np.nan]
                    ce = float(np.linalg.norm(b.frame[:3, 3] - np.asarray(frames[lv])[:3, 3]))
                    ae = float(axis_angles_deg(b.anatomical[:3, :3],
                                               np.asarray(frames["anatomical"][lv])[:3, :3]).max()) \
                        if np.isfinite(b.anatomical).all() else float("nan")
                    sag, cor = np.subtract(_tilts(b.anatomical), _tilts(np.asarray(frames["anatomical"][lv])))
                    tilts.setdefault((mode, protocol, density), []).append((sag, cor))
                    import trimesh

                    vr = b.checks.model_volume_mm3 / trimesh.Trimesh(Vt, Ft).volume
                    print(f"{protocol:12s}{density:14s}{mode:9s}{lv:6s}{np.median(d):11.3f}"
                          f"{np.percentile(d, 90):6.2f}{ce:8.2f}{ae:7.2f}{vr:9.3f}{dt:6.1f}"
                          f"{faces_z[0]:+7.2f}{faces_z[1]:5.0%}{faces_z[2]:+7.2f}{faces_z[3]:5.0%}"
                          f"{sag:+7.2f}{cor:+7.2f}")
                    pooled.setdefault(mode, []).append((np.median(d), ce, ae))
    for mode, rows in pooled.items():
        R = np.array(rows)
        print(f"{mode}: worst level over every protocol and bone: surface median {R[:, 0].max():.3f} mm, "
              f"body centre {R[:, 1].max():.2f} mm, axes {np.nanmax(R[:, 2]):.2f} deg ({len(R)} levels)")
        spans = np.array([np.ptp(np.array(t), axis=0) for k, t in tilts.items() if k[0] == mode])
        print(f"{mode}: the frames' tilt errors between two levels of a CT, at most: sagittal "
              f"{np.nanmax(spans[:, 0]):.2f} deg, coronal {np.nanmax(spans[:, 1]):.2f} deg (what a kyphosis or a "
              "Cobb angle measured on these frames would carry with exact poses)")


def _tilts(frame):
    """Sagittal and coronal tilt (deg) of an anatomical frame in the CT's RAS axes, as the
    clinical parameters define them (:func:`spinereport.clinical.level_angles`)."""
    coronal, sagittal, _ = level_angles(np.asarray(frame, float)[:3, :3])
    return float(sagittal), float(coronal)


# ------------------------------------------------------------------ fits

def _fit_errors(case: Path) -> dict:
    """Relative-pose errors (level -> (6,)) of ``spinereport run`` on a case, kept beside it
    (``<case>.errors.json``) so that later invocations reuse them."""
    from spinereport.pipeline import RunOptions, run_case

    keep = case.with_name(case.name + ".errors.json")
    if keep.is_file():
        return {lv: np.asarray(e, float) for lv, e in json.loads(keep.read_text()).items()}
    t = time.perf_counter()
    out = run_case(case, options=RunOptions(report=False))
    result = getattr(out, "result", out)
    errors = {lv: np.asarray(e, float) for lv, e in result.errors.items()}
    keep.write_text(json.dumps({lv: e.tolist() for lv, e in errors.items()}))
    log(f"fitted {case.name} in {time.perf_counter() - t:.0f} s")
    return errors


def _rmse(E):
    E = np.asarray(E, float).reshape(-1, 6)
    E = E[np.isfinite(E).all(1)]
    return np.sqrt((E ** 2).mean(0)) if len(E) else np.full(6, np.nan)


def built_case(case: Path, dest: Path, *, own_frames: bool) -> Path:
    """``case`` with its models made by ``spinereport models`` from its CT; with
    ``own_frames``, their frames too (truth.json dropped: the phantom's truth is then the
    CT's relative positions in those frames)."""
    if (dest / "case.toml").is_file():
        return dest
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(case, tmp, ignore=shutil.ignore_patterns("ct", "models-*"))
    shutil.rmtree(tmp / "models")
    built = ctmodels.build_models(case / "ct" / "ct.nii.gz", case / "ct" / "labels.nii.gz", tmp / "models")
    bad = {lv: b.reason for lv, b in built.items() if b.status != "ok"}
    if bad:
        raise RuntimeError(f"{case.name}: spinereport models failed: {bad}")
    if own_frames:
        (tmp / "frames.json").unlink()
        (tmp / "truth.json").unlink()
        text = (tmp / "case.toml").read_text().replace('truth = "truth.json"\n', "")
        (tmp / "case.toml").write_text(text)
    tmp.rename(dest)
    return dest


def fits(work: Path, *, protocols, densities, levels, seeds, modality, true_frames) -> None:
    errs = {"true": []}
    names = []
    for protocol in protocols:
        for density in densities:
            names.append(f"{protocol}/{density}")
            errs[names[-1]] = []
            if true_frames:
                errs[names[-1] + " (true frames)"] = []
    for seed in seeds:
        true_err = None
        for protocol in protocols:
            for density in densities:
                case = simulate(work, protocol=protocol, density=density, levels=levels, seed=seed,
                                modality=modality, pixel_mm=None)
                if true_err is None:         # the same radiographs and clicks for every protocol
                    true_err = _fit_errors(case)
                    errs["true"].append(true_err)
                variants = [(f"{protocol}/{density}", True)] + (
                    [(f"{protocol}/{density} (true frames)", False)] if true_frames else [])
                for name, own in variants:
                    bc = built_case(case, case.with_name(case.name + ("-built" if own else "-built-tf")),
                                    own_frames=own)
                    errs[name].append(_fit_errors(bc))
    print(f"fits on the same radiographs and clicks ({modality}, levels {levels}, seeds {seeds[0]}-{seeds[-1]}): "
          "pooled RMSE of the relative-pose errors (deg, mm) over levels and seeds")
    print(f"{'models':34s}" + "".join(f"{c:>8s}" for c in COMPONENTS) + f"{'max |Δ| rot':>13s}{'max |Δ| tr':>12s}")
    ref = _rmse([e for d in errs["true"] for e in d.values()])
    for name, runs in errs.items():
        r = _rmse([e for d in runs for e in d.values()])
        delta = np.abs(r - ref)
        tail = "" if name == "true" else f"{delta[:3].max():13.3f}{delta[3:].max():12.3f}"
        print(f"{name:34s}" + "".join(f"{x:8.3f}" for x in r) + tail)
    print("(models 'P/D': built by spinereport models from the clinical CT of protocol P, bone D, "
          "with its own frames; 'true': the true surfaces and frames)")


def real_thick(path: Path, *, slices, phases) -> None:
    """The real CT resampled to thick slices (each slice the mean of the CT, linearly
    interpolated, over its thickness), its label with it; each level's anatomical Z
    against the one built from the CT as it is."""
    from spinereport.axes import anatomical_axes
    from spinereport.models import body_part

    hu, A = ctmodels.read_ct(path / "ct.nii.gz")
    seg = ctmodels.read_segmentation(path, hu.shape, A)
    dz = float(np.linalg.norm(A[:3, 2]))
    print(f"real CT {path} ({dz:g} mm slices) resampled to thick slices: each level's Z against the one built "
          "from the CT as it is (deg)")
    print(f"{'level':6s}{'slices':>7s}{'phase':>6s}{'surface Z':>10s}{'used Z':>8s}  Z from")
    for lv, mask in seg.vertebrae.items():
        ref = ctmodels.build_level(hu, A, mask, lv, others=seg.others & ~mask)
        if ref.status != "ok":
            print(f"{lv:6s} the reference failed: {ref.reason}")
            continue
        z_ref = ref.anatomical[:3, 2]
        f = dz / 3.0                                    # a fine grid along z, 3 steps per slice
        zf = np.arange(0.0, hu.shape[2] - 1 + 1e-9, f / dz)
        grid = np.meshgrid(np.arange(hu.shape[0]), np.arange(hu.shape[1]), zf, indexing="ij")
        fine = ndimage.map_coordinates(hu, grid, order=1)
        cover = ndimage.map_coordinates(mask.astype(np.float32), grid, order=1)
        others = ndimage.map_coordinates((seg.others & ~mask).astype(np.float32), grid, order=1)
        for W in slices:
            for ph in phases:
                k, s0 = int(round(W / f)), int(round(ph / f))
                n = (fine.shape[2] - s0) // k

                def thick(x):
                    return x[:, :, s0:s0 + n * k].reshape(x.shape[0], x.shape[1], n, k).mean(3)

                At = A.copy()
                At[:3, 2] = A[:3, 2] * (k * f / dz)
                At[:3, 3] = A[:3, 3] + A[:3, 2] * ((s0 + (k - 1) / 2) * f / dz)
                b = ctmodels.build_level(thick(fine).astype(np.float32), At, thick(cover) > 0.5, lv,
                                         others=thick(others) > 0.5)
                if b.status != "ok":
                    print(f"{lv:6s}{W:7.1f}{ph:6.1f} failed: {b.reason}")
                    continue
                surf = anatomical_axes(b.vertices, b.faces, body=body_part(b.vertices, b.faces))
                angle = [float(np.degrees(np.arccos(np.clip(abs(z @ z_ref), -1.0, 1.0))))
                         for z in (surf.frame[:3, 2], b.anatomical[:3, 2])]
                print(f"{lv:6s}{W:7.1f}{ph:6.1f}{angle[0]:10.2f}{angle[1]:8.2f}  {b.checks.axes_quality['z_source']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("real", help="the real CT")
    r.add_argument("path", nargs="?", type=Path, default=ROOT / "tests" / "data" / "real-ct-t12")
    t = sub.add_parser("real-thick", help="the real CT resampled to thick slices: the anatomical Z against the "
                                          "CT's own")
    t.add_argument("path", nargs="?", type=Path, default=ROOT / "tests" / "data" / "real-ct-t12")
    t.add_argument("--slices", nargs="+", type=float, default=[2.5, 3.0], help="slice thicknesses, mm")
    t.add_argument("--phases", nargs="+", type=float, default=[0.0, 1.0],
                   help="where the first slice starts, mm from the CT's first")
    for name, lv in (("sim", "T12-L2"), ("fits", "T11-L5")):
        s = sub.add_parser(name)
        s.add_argument("--protocols", nargs="+", default=list(CT_PROTOCOLS), choices=list(CT_PROTOCOLS))
        s.add_argument("--densities", nargs="+", default=list(BONE_DENSITIES), choices=list(BONE_DENSITIES))
        s.add_argument("--levels", default=lv)
        s.add_argument("--work", type=Path, default=ROOT / "out" / "ct_models")
    sub.choices["sim"].add_argument("--seed", type=int, default=1)
    sub.choices["sim"].add_argument("--modes", nargs="+", default=["auto"], choices=list(SURFACE_MODES))
    f = sub.choices["fits"]
    f.add_argument("--seeds", type=int, default=3)
    f.add_argument("--first-seed", type=int, default=2000)
    f.add_argument("--modality", choices=("eos", "conventional"), default="eos")
    f.add_argument("--true-frames", action="store_true",
                   help="also fit the built surfaces with the true frames")
    a = ap.parse_args(argv)
    if a.what == "real":
        real(a.path)
        return 0
    if a.what == "real-thick":
        real_thick(a.path, slices=a.slices, phases=a.phases)
        return 0
    a.work.mkdir(parents=True, exist_ok=True)
    if a.what == "sim":
        sim(a.work, protocols=a.protocols, densities=a.densities, levels=a.levels, seed=a.seed, modes=a.modes)
    else:
        fits(a.work, protocols=a.protocols, densities=a.densities, levels=a.levels,
             seeds=list(range(a.first_seed, a.first_seed + a.seeds)), modality=a.modality,
             true_frames=a.true_frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
