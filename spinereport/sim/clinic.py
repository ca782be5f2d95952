"""The clinic world of :func:`spinereport.sim.simulate.simulate_case` (``world="clinic"``).

It puts together, for one simulated patient:

1. the patient's vertebrae, every level C1-L5 (:func:`patient_vertebrae`): realistic
   shapes and sizes of their own (:func:`~spinereport.sim.anatomy.patient_anatomy`,
   :func:`~spinereport.sim.anatomy.realistic_vertebra`), the real mean lumbar shapes
   varied for the patient where ``anatomy="mean-lumbar"``; the levels the case does not
   simulate are still in the radiographs;
2. the radiographs (:func:`radiographs`): the torso (:mod:`.torso`, with the CT
   protocol's sampling on its line integrals: a box of one slice vertically and one
   voxel across, magnified), the case's vertebrae from their CT sub-volumes (their
   excess over soft tissue as cortical bone), the rig's acrylic plates and steel balls
   (:mod:`.rigs`), through the clinic's beam and detector (:mod:`.detector`);
3. the operators (:func:`operator_points`): each draws their habits
   (:func:`~spinereport.sim.operator.draw_operator`) and picks on the outline as it is
   visible in the radiograph (:func:`~spinereport.sim.operator.visible_outline`), on the
   vertebra's own shadow as sharp as a real bone's (:func:`_own_shadow`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..levels import LEVELS
from .operator import VISIBLE_MM

__all__ = ["CLINIC_PLACEMENT", "patient_vertebrae", "radiographs", "Shot", "operator_points", "Draw"]

#: Where the clinic's patients stand (overrides of the clean world's placement): the
#: body, not the spine, near the middle of the beam.
CLINIC_PLACEMENT = {"eos": {"spine_y_mm": -45.0}, "conventional": {"spine_y_mm": -50.0}}

#: Soft tissue around the CT's bone (its HU in the vertebrae's sub-volumes) as water.
_SOFT_WATER = 1.04


def patient_vertebrae(levels, anatomy: str, *, rng) -> dict:
    """Every level C1-L5 of one patient: the case's ``levels`` on a 0.9 mm grid, the
    others (in the radiographs only) on a 1.3 mm one.

    Returns
    -------
    dict level -> :class:`~spinereport.sim.anatomy.Vertebra`
    """
    from dataclasses import replace

    from .anatomy import MEAN_LUMBAR_LEVELS, patient_anatomy, realistic_vertebra, varied_mean_lumbar

    if anatomy not in ("procedural", "mean-lumbar"):
        raise ValueError(f"anatomy must be 'procedural' or 'mean-lumbar', got {anatomy!r}")
    shapes = patient_anatomy(rng)
    mean = varied_mean_lumbar(rng) if anatomy == "mean-lumbar" else {}
    out = {}
    for lv in LEVELS:
        if lv in mean and lv in MEAN_LUMBAR_LEVELS:
            v = mean[lv]
            V = v.vertices
            body = V[(np.abs(V[:, 0]) < 12.0) & (V[:, 1] > 0.0)]
            out[lv] = replace(v, height_mm=float(np.ptp(body[:, 2])))
        else:
            out[lv] = realistic_vertebra(lv, *shapes[lv], voxel_mm=0.9 if lv in levels else 1.3)
    return out


@dataclass
class Shot:
    """The clinic world's radiographs and what the operators need of them.

    ``own[level][view]`` is ``(row0, col0, image)``: the vertebra's own shadow in a
    window of the radiograph (mm of bone along each ray inside its true surface, blurred
    by the detector's core: :func:`_own_shadow`).
    """

    images: dict
    markers: dict
    own: dict
    description: dict = field(default_factory=dict)


def _ct_footprint(paths: dict, camera, spacing_mm, at_world) -> None:
    """Blur line-integral images by the CT protocol's voxel, as projected at ``at_world``."""
    import cv2

    from .volume import CT_SPACING_MM

    p = np.asarray(at_world, float)
    c0 = camera.project(p[None])[0]
    h_axis = 0 if getattr(camera, "view", None) == "frontal" else 1
    if not hasattr(camera, "view"):      # a pinhole: its column's world axis
        d = [np.abs(camera.project((p + e)[None])[0][0] - c0[0]) for e in np.eye(3)[:2]]
        h_axis = int(np.argmax(d))
    e_h = np.eye(3)[h_axis]
    m_h = abs(camera.project((p + e_h)[None])[0][0] - c0[0]) * spacing_mm[1]
    m_v = abs(camera.project((p + [0.0, 0.0, 1.0])[None])[0][1] - c0[1]) * spacing_mm[0]
    kx = max(1, int(round(CT_SPACING_MM[h_axis] * m_h / spacing_mm[1])))
    kz = max(1, int(round(CT_SPACING_MM[2] * m_v / spacing_mm[0])))
    if kx == 1 and kz == 1:
        return
    for m, img in paths.items():
        paths[m] = cv2.blur(img, (kx, kz), borderType=cv2.BORDER_REPLICATE)


def _sampling_factor(camera, spacing_mm, at_world) -> int:
    """Every how many pixels a CT voxel's shadow is still sampled about twice: the CT's
    in-plane voxel across the image, its slice up it (at least 1)."""
    from .volume import CT_SPACING_MM

    p = np.asarray(at_world, float)
    c0 = camera.project(p[None])[0]
    across = max(abs(camera.project((p + e)[None])[0][0] - c0[0]) for e in np.eye(3)[:2])    # px per mm
    up = abs(camera.project((p + [0.0, 0.0, 1.0])[None])[0][1] - c0[1])
    return max(1, int(round(0.5 * min(CT_SPACING_MM[0] * across, CT_SPACING_MM[2] * up))))


def _window(camera, corners, shape, pad=3):
    uv = camera.project(corners)
    c0 = max(int(np.floor(uv[:, 0].min())) - pad, 0)
    c1 = min(int(np.ceil(uv[:, 0].max())) + pad + 1, shape[1])
    r0 = max(int(np.floor(uv[:, 1].min())) - pad, 0)
    r1 = min(int(np.ceil(uv[:, 1].max())) + pad + 1, shape[0])
    return (r0, r1, c0, c1) if (r1 > r0 and c1 > c0) else None


def _spine_region(camera, centres, shape, spacing_mm, half_mm=30.0):
    """Where the automatic exposure measures: around the projected body centres."""
    uv = camera.project(np.asarray(centres, float))
    H, W = shape
    rows = np.arange(H)
    order = np.argsort(uv[:, 1])
    col = np.interp(rows, uv[order, 1], uv[order, 0])
    inside = (rows >= uv[:, 1].min() - half_mm / spacing_mm[0]) & (rows <= uv[:, 1].max() + half_mm / spacing_mm[0])
    cc = np.arange(W)[None, :]
    mask = (np.abs(cc - col[:, None]) <= half_mm / spacing_mm[1]) & inside[:, None]
    return mask


def radiographs(cams, shape, spacing_mm, *, modality, levels, all_vertebrae, standing, G_w, W, A, subvols,
                step_mm, rig=None, arms=None, rngs, log=None) -> Shot:
    """Both radiographs of a clinic-world case (see the module docstring).

    ``W`` and ``A`` are the case levels' anatomical poses (world and CT), ``subvols``
    their CT sub-volumes, ``G_w @ spine_poses(all_vertebrae, standing)`` places the
    others; ``rngs`` the clinic's random streams (``torso``, ``detector``, ``rig``).
    """
    from . import drr
    from .detector import detector_for, expose
    from .rigs import rig as make_rig
    from .spine import spine_poses
    from .torso import build_torso, hounsfield

    say = log or (lambda m: None)
    S_all = spine_poses(all_vertebrae, standing)
    poses = {lv: (W[lv] if lv in W else G_w @ S_all[lv]) for lv in LEVELS}
    if arms is None:
        arms = ("forward", "clavicles")[int(rngs["torso"].integers(2))] if modality == "eos" else "clavicles"
    torso = build_torso(poses, all_vertebrae, rng=rngs["torso"], arms=arms,
                        background_levels=[lv for lv in LEVELS if lv not in levels])
    say(f"torso: {len(torso.parts)} parts, arms {arms}")
    markers, plates, ball_r, rig_name = {}, [], 0.0, None
    if modality == "conventional":
        rig_name = rig or "oblique"
        rg = make_rig(rig_name, rng=rngs["rig"] if rig_name != "oblique" else None)
        markers, plates, ball_r = rg.markers(), rg.plates(), rg.ball_radius_mm
    hu_bone = hounsfield({"bone": 1.0})
    soft = 40.0
    images, own, dets = {}, {lv: {} for lv in levels}, {}
    centres = [poses[lv][:3, 3] for lv in levels]
    mid = np.mean([poses[lv][:3, 3] for lv in LEVELS], axis=0)
    for view, cam in cams.items():
        # the torso and the vertebrae's CT are sampled about every half voxel (projected)
        f = _sampling_factor(cam, spacing_mm, mid)
        paths = torso.line_integrals(cam, shape, factor=f)
        _ct_footprint(paths, cam, spacing_mm, mid)
        for V, F in plates:
            img = np.ascontiguousarray(paths["water"], np.float64)
            drr.add_mesh(img, cam, V, F, weight=1.16)
            paths["water"] = img
        det = detector_for(modality, view)
        dets[view] = asdict(det)
        bone = np.zeros(shape, np.float32)
        for lv in levels:
            sv = subvols[lv]
            mu = np.maximum(sv.hu - soft, 0.0) / (hu_bone - soft)
            w2v = W[lv] @ np.linalg.inv(A[lv])
            n = np.array(sv.hu.shape) - 1
            corners = np.array([[i, j, k, 1.0] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])])
            corners = (corners @ (w2v @ sv.affine).T)[:, :3]
            box = _window(cam, corners, shape, pad=3 + f)
            if box is None:
                continue
            r0, r1, c0, c1 = box
            cs = ((r1 - r0 - 1) // f + 2, (c1 - c0 - 1) // f + 2)
            coarse = np.zeros(cs)
            drr.add_volume(coarse, drr.crop_camera(cam, r0, c0, factor=f), mu, sv.affine, w2v, step_mm=step_mm)
            crop = drr.upsample(coarse, (r1 - r0, c1 - c0), f)
            bone[r0:r1, c0:c1] += crop
            own[lv][view] = (r0, c0, _own_shadow(all_vertebrae[lv], poses[lv], drr.crop_camera(cam, r0, c0),
                                                 crop.shape, det, spacing_mm))
        paths["bone"] = paths["bone"] + bone
        paths["water"] = paths["water"] - _SOFT_WATER * bone
        if markers:
            steel = np.zeros(shape)
            drr.add_solids(steel, cam, [drr.Solid("ellipsoid", tuple(c), (ball_r,) * 3, 1.0) for c in markers.values()],
                           supersample=4)
            paths["steel"] = steel
        region = _spine_region(cam, centres, shape, spacing_mm)
        images[view] = expose(paths, spacing_mm, det, rng=rngs["detector"], spine_region=region).image
        say(f"radiograph {view}")
    desc = {"arms": arms, "habitus": torso.habitus, "rig": rig_name, "ball_radius_mm": ball_r,
            "detectors": dets, "torso_parts": len(torso.parts)}
    return Shot(images, markers, own, desc)


def _own_shadow(vertebra, pose, camera, shape, det, spacing_mm) -> np.ndarray:
    """A vertebra's own shadow as an operator sees it, mm of bone: the path of each ray
    inside its true surface at ``pose`` (local anatomical -> world), blurred by the
    detector's core. A real bone's edge is as sharp as its cortex and the detector make
    it; the CT sub-volume the radiograph is made of (voxels of 0.6 x 0.6 x 1 mm) would
    blur it further and move the visible edge by the local thickness."""
    from . import drr

    V = vertebra.vertices @ pose[:3, :3].T + pose[:3, 3]
    sharp = np.zeros(shape, np.float64)
    drr.add_mesh(sharp, camera, V, vertebra.faces)
    return _core_blur(sharp, det, spacing_mm)


def _core_blur(img, det, spacing_mm):
    """What the detector's core blur (and slot) make of a shadow."""
    import cv2

    out = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigmaX=det.mtf_sigma_mm[1] / spacing_mm[1],
                           sigmaY=det.mtf_sigma_mm[0] / spacing_mm[0])
    if det.slot_mm > 0:
        k = max(1, int(round(det.slot_mm / spacing_mm[0])))
        out = cv2.blur(out, (1, k))
    return out


@dataclass
class Draw:
    """One operator's picks of a case: ``points`` as points.json holds them."""

    operator: object
    points: dict


def operator_points(shot: Shot, cams, spacing_mm, *, levels, W, verts, n: int, rng,
                    visible_mm: float = VISIBLE_MM, without=()) -> list:
    """``n`` operators' picks of every level in both views (:class:`Draw` each), on the
    outlines where each vertebra's own shadow reaches ``visible_mm`` of bone; the
    operators are drawn as ever, then lose the habits ``without``
    (:func:`~spinereport.sim.operator.without_habits`)."""
    from ..models import mesh_edges
    from .operator import (draw_operator, on_radiograph, pick_centre_operator, pick_visible, visible_outline,
                           without_habits)

    outlines = {}
    for lv in levels:
        v = verts[lv]
        Vw = v.vertices @ W[lv][:3, :3].T + W[lv][:3, 3]
        e = mesh_edges(v.faces)
        for view, cam in cams.items():
            if view not in shot.own[lv]:
                raise ValueError(f"{lv} is outside the {view} radiograph")
            r0, c0, img = shot.own[lv][view]
            outlines[lv, view] = on_radiograph(visible_outline(cam.project(Vw), v.faces, img, (r0, c0), spacing_mm,
                                                               edges=e, threshold=visible_mm),
                                               np.shape(shot.images[view]))
    draws = []
    for _ in range(n):
        op = without_habits(draw_operator(rng), without)
        pts = {}
        for lv in levels:
            pts[lv] = {}
            for view, cam in cams.items():
                cont = pick_visible(outlines[lv, view], op, spacing_mm, rng=rng, shape=np.shape(shot.images[view]))
                if len(cont) < 6:
                    raise RuntimeError(f"{lv} {view}: the visible outline is too short to pick on")
                cen = pick_centre_operator(cam, W[lv][:3, 3], op, spacing_mm, rng=rng)
                pts[lv][view] = {"center": [float(x) for x in cen], "contour": [[float(a), float(b)] for a, b in cont]}
        draws.append(Draw(op, pts))
    return draws
