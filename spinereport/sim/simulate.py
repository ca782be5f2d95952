"""Simulated acquisitions with ground truth: ``spinereport simulate OUT_CASE ...``.

:func:`simulate_case` writes a complete case to ``CASE_FORMAT.md``:

1. anatomy (:mod:`.anatomy`): the true surface of every level, in its anatomical local
   frame (origin at the body centroid);
2. two postures (:mod:`.spine`): the CT's and the standing one. ``mode="phantom"``: the
   CT shape *is* the standing shape, the whole spine moved rigidly into the standing
   world (a phantom, as in the paper; ``ct_is_truth = true``). ``mode="posture"``: the CT
   is the flatter supine shape, the standing spine has its own lordosis, kyphosis and
   optional scoliosis;
3. the CT (:mod:`.volume`): each vertebra voxelised at 0.586 × 0.586 × 1.0 mm with a
   cortical shell and cancellous core, CT noise added; the models are made from it as
   the paper does, by a bone threshold and marching cubes
   (:func:`spinereport.ctmodels.surface_from_volume`), so they carry segmentation error
   (``models="threshold"``, the default). With ``models="ct"`` they are made instead as a
   clinical case's are: from a clinical CT of protocol ``ct_protocol`` and bone
   ``bone_density`` (:func:`.volume.clinical_ct`, thoracic rib heads included) and its
   network-like labels, by ``spinereport models``'s own :func:`spinereport.ctmodels.build_level`,
   with its ``models.json`` beside them;
   ``models="true"`` writes the true surfaces (for benchmarks that compare with them);
4. the radiographs (:mod:`.drr`): line integrals through the noise-free bone
   sub-volumes placed at their standing poses, an analytic torso (soft tissue 40 HU,
   lungs -800 HU, neck and head) and, for the conventional system, 54 steel balls on
   three marker panels; blur, quantum noise, 16-bit PNG, bone brighter;
5. the operator (:mod:`.operator`): ~20 contour points per view per level on the outline
   of the *true* surface at its true pose, body centres and marker detections, all noisy.

This is the clean world (``world="clean"``, the default). With ``world="clinic"``
(:mod:`.clinic`) steps 1, 4 and 5 are the clinic's: every level C1-L5 of one patient
with realistic shapes, a torso of ribs, shoulders, arms, pelvis and organs, the clinic's
beam and detector and a user's marker rig, and operators who pick what the radiograph
shows (``operators`` of them: ``points.json``, ``operators/points-NN.json``).

Frames (``frames.json``, local -> CT RAS) have the RAS axes of the CT and their origin at
the true body centroid; ``truth.json`` gives the true standing pose of that same local
frame. ``frames.json`` also holds, under ``"anatomical"``, each level's true anatomical
frame (the vertebra's own axes, local-anatomical -> CT RAS). The case directory is written atomically (a temporary directory, then a rename).

World frames: EOS as the contract says (isocentre at the height of the bottom image row);
conventional: the table frame, origin on the table's rotation axis at the table top, +Z
up, oriented as the EOS world at table angle 0°. The marker panels stand on the table,
their lower edge 780 mm above it (balls from 970 mm up), around the torso at 45°, 135° and
315° so that no panel is edge-on in either view, and rotate with the subject
(:func:`marker_panels`).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import tomllib
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import EOSView, PinholeView
from ..levels import level_index
from .anatomy import MEAN_LUMBAR_LEVELS, PROCEDURAL_LEVELS, Vertebra, mean_lumbar_vertebrae, procedural_vertebra
from .operator import VISIBLE_MM
from .spine import STANDING, SUPINE, Posture, parse_levels, spine_poses

__all__ = ["EOS_DEFAULTS", "CONVENTIONAL_DEFAULTS", "simulate_case", "add_arguments", "run",
           "ensure_demo_cases", "simulation_record", "marker_panels", "conventional_cameras", "torso_solids"]

#: EOS geometry of the paper: SDD, source-isocentre, 5.6 px/mm, 340 × 970 mm.
EOS_DEFAULTS = dict(source_to_detector_mm=1300.0, source_to_isocenter_mm=987.0,
                    pixel_mm=1 / 5.6, width_mm=340.0, height_mm=970.0, l5_height_mm=260.0, spine_y_mm=10.0,
                    blur_mm=0.3, photons=3.0e4)
#: Conventional system of the paper: SDD 2000 mm, 5.0 px/mm, 524 × 846 mm.
CONVENTIONAL_DEFAULTS = dict(source_to_detector_mm=2000.0, table_axis_to_detector_mm=250.0,
                             pixel_mm=0.2, width_mm=524.0, height_mm=846.0, l5_height_mm=1000.0, spine_y_mm=-10.0,
                             detector_centre_height_mm=1250.0, blur_mm=0.35, photons=2.0e4)

#: Version of the simulator's output; demo cases written by another version are remade.
SIM_VERSION = 8

#: The simulated worlds: today's kind one, and one as hard as the clinic (:mod:`.clinic`).
WORLDS = ("clean", "clinic")

MU_W = 0.0206              # water, 1/mm (see drr.MU_WATER_PER_MM)
HU_SOFT, HU_LUNG = 40.0, -800.0
MU_STEEL = 0.30            # 1/mm
BALL_RADIUS_MM = 1.5


# ------------------------------------------------------------------ geometry

def marker_panels(*, radius_mm: float = 210.0, bottom_mm: float = 780.0) -> dict:
    """World (table-frame) centres of the 54 steel balls, ``{id: [x, y, z]}`` mm.

    Three vertical planar panels (A, B, C) of 3 × 6 balls (40 mm apart across, 100 mm
    apart up), tangent to a circle of ``radius_mm`` about the table axis at azimuths
    45°, 135° and 315° from +X, so that each is seen at 45° in both views (none
    edge-on); their lower edge ``bottom_mm`` above the table, the lowest balls 190 mm
    higher. Panel B is raised by 55 mm and panel C shifted 20 mm along itself: with
    the nominal cameras of :func:`conventional_cameras` no two ball shadows come closer
    than ~9 mm at the detector in either view (A and C overlap in the frontal view, A
    and B in the lateral), and every ball is at least 30 mm inside the image.
    """
    out = {}
    for name, az, dz, shift in (("A", 45.0, 0.0, 0.0), ("B", 135.0, 55.0, 0.0), ("C", 315.0, 0.0, -20.0)):
        a = np.radians(az)
        centre = radius_mm * np.array([np.cos(a), np.sin(a)])
        tangent = np.array([-np.sin(a), np.cos(a)])
        k = 1
        for row in range(6):
            z = bottom_mm + 190.0 + 100.0 * row + dz
            for col in (-1, 0, 1):
                xy = centre + (40.0 * col + shift) * tangent
                out[f"{name}{k:02d}"] = [float(xy[0]), float(xy[1]), float(z)]
                k += 1
    return out


def conventional_cameras(rng, shape, pixel_mm, *, source_to_detector_mm=2000.0,
                         table_axis_to_detector_mm=250.0, detector_centre_height_mm=1250.0):
    """Pinhole cameras of the two table angles, in the table frame.

    At 0° the tube is on the -Y side, the detector on +Y; at 90° the table (subject and
    panels) has turned so that, in the table frame, the tube is on the -X side. Each
    pose is perturbed (tube position by a few mm, detector orientation by ~0.2°,
    principal point by a few pixels). The lateral image is stored mirrored, as the
    contract asks (its column grows with world +Y), so its ``P`` is a mirrored camera.

    Returns
    -------
    dict view -> PinholeView, dict view -> description (for simulation.json)
    """
    H, W = shape
    f = source_to_detector_mm / pixel_mm
    a = source_to_detector_mm - table_axis_to_detector_mm
    cams, desc = {}, {}
    ex, ey, ez = np.eye(3)
    for view, C0, R0 in (("frontal", np.array([0.0, -a, detector_centre_height_mm]), np.array([ex, -ez, ey])),
                         ("lateral", np.array([-a, 0.0, detector_centre_height_mm]), np.array([ey, -ez, ex]))):
        C = C0 + rng.normal(0.0, 3.0, 3)
        Rp = Rotation.from_rotvec(rng.normal(0.0, np.radians(0.2), 3)).as_matrix()
        R = Rp @ R0
        K = np.array([[f, 0.0, (W - 1) / 2 + rng.normal(0, 4)],
                      [0.0, f, (H - 1) / 2 + rng.normal(0, 4)],
                      [0.0, 0.0, 1.0]])
        P = K @ np.c_[R, -R @ C]
        P = P / np.linalg.norm(P[2, :3])
        cams[view] = PinholeView(P)
        desc[view] = {"source_mm": C.tolist(), "R_camera_from_world": R.tolist(), "K": K.tolist(),
                      "P": P.tolist()}
    return cams, desc


def torso_solids(spine_world: dict) -> list:
    """Analytic soft tissue and lungs around a standing spine (world mm).

    The torso is a stack of 5 mm elliptic-cylinder slabs (semi-axes 160 × 120 mm) that
    follow the spine in the sagittal plane (centre 35 mm anterior of the bodies), from
    150 mm below L5 to T1; a neck (65 × 72 mm, centred 5 mm anterior of the bodies)
    above; a head ellipsoid above the top level; lungs
    (ellipsoids, -800 HU) either side of the thoracic spine.
    """
    from .drr import Solid

    mu_soft = MU_W * (1000.0 + HU_SOFT) / 1000.0
    names = sorted(spine_world, key=level_index)
    pts = np.array([spine_world[n] for n in names])        # cranial first
    z = pts[:, 2]
    order = np.argsort(z)

    def at(zq, k):
        return float(np.interp(zq, z[order], pts[order, k]))

    zlo = z.min() - 150.0
    top_trunk = _at_level(spine_world, "T1", default=z.max() - 60.0)
    solids = []
    dz = 5.0
    for z0 in np.arange(zlo, top_trunk, dz):
        zc = min(z0 + dz / 2, z.max())
        solids.append(Solid("cylinder", (at(zc, 0) * 0.5, at(zc, 1) + 35.0, 0.0), (160.0, 120.0, 1.0),
                            mu_soft, (float(z0), float(z0 + dz))))
    ztop = z.max() + 70.0
    neck0 = zlo + dz * np.ceil((top_trunk - zlo) / dz)        # where the last trunk slab ends
    for z0 in np.arange(neck0, ztop, dz):
        zc = min(z0 + dz / 2, z.max())
        solids.append(Solid("cylinder", (at(zc, 0), at(zc, 1) + 5.0, 0.0), (65.0, 72.0, 1.0),
                            mu_soft, (float(z0), float(z0 + dz))))
    solids.append(Solid("ellipsoid", (at(z.max(), 0), at(z.max(), 1) + 30.0, ztop + 80.0),
                        (75.0, 95.0, 105.0), mu_soft))
    t7 = np.array(spine_world.get("T7", pts[len(pts) // 2]))
    if any(n.startswith("T") for n in names):
        mu_l = MU_W * (HU_LUNG - HU_SOFT) / 1000.0
        for s in (-1, 1):
            solids.append(Solid("ellipsoid", (t7[0] + s * 78.0, t7[1] + 50.0, t7[2] + 10.0),
                                (52.0, 72.0, 125.0), mu_l))
    return solids


def _at_level(d, name, *, default):
    return float(d[name][2]) if name in d else float(default)


# ------------------------------------------------------------------ the subject

def _anatomy(levels, anatomy):
    if anatomy not in ("procedural", "mean-lumbar"):
        raise ValueError(f"anatomy must be 'procedural' or 'mean-lumbar', got {anatomy!r}")
    bad = [lv for lv in levels if lv not in PROCEDURAL_LEVELS]
    if bad:
        raise ValueError(f"levels {bad} are not modelled; use levels within C1-L5")
    out = {}
    real = mean_lumbar_vertebrae() if anatomy == "mean-lumbar" and set(levels) & set(MEAN_LUMBAR_LEVELS) else {}
    for lv in levels:
        if lv in real:
            v = real[lv]
            V = v.vertices
            body = V[(np.abs(V[:, 0]) < 12.0) & (V[:, 1] > 0.0)]
            out[lv] = replace(v, height_mm=float(np.ptp(body[:, 2])))
        else:
            out[lv] = procedural_vertebra(lv)
    return out


def _jitter(posture: Posture, rng, scale_deg: float) -> Posture:
    d = rng.normal(0.0, scale_deg, 4)
    return replace(posture, lumbar_lordosis_deg=posture.lumbar_lordosis_deg + d[0],
                   thoracic_kyphosis_deg=posture.thoracic_kyphosis_deg + d[1],
                   cervical_lordosis_deg=posture.cervical_lordosis_deg + d[2],
                   l5_inclination_deg=posture.l5_inclination_deg + 0.5 * d[3])


def _rigid(rot_deg, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", rot_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


# ------------------------------------------------------------------ main entry

def simulate_case(out_dir, *, modality: str, levels="C3-L5", seed: int = 0, mode: str = "phantom",
                  scoliosis_deg: float = 0.0, axial_rotation_deg: float = 0.0,
                  contour_noise_mm: float = 0.5, centre_noise_mm: float = 2.0,
                  marker_noise_px: float = 0.3, detections: bool = True,
                  anatomy: str = "procedural", n_contour: int = 20, pixel_mm: float | None = None,
                  ct_noise_hu: float = 15.0, threshold_hu: float = 400.0, step_mm: float = 0.5, name: str | None = None,
                  models: str = "threshold", ct_protocol: str = "spine-1.0", bone_density: str = "adult",
                  write_ct: bool = False, overwrite: bool = False, verbose: bool = False,
                  world: str = "clean", operators: int = 1, rig: str | None = None,
                  arms: str | None = None, visible_mm: float = VISIBLE_MM, operators_without=()) -> Path:
    """Write a simulated case with ground truth.

    Parameters
    ----------
    out_dir : path
        The case directory to create (its parent must exist or is created).
    modality : {"eos", "conventional"}
    levels : str or sequence of str
        ``"C3-L5"``, ``"L1-L5"``, ``"C1-C7"``, ``"T11,T12"`` ...; levels within C1-L5
        (C1 and C2 are fitted but belong to no region).
    seed : int
        Everything random follows from it: the same seed writes the same case.
    mode : {"phantom", "posture"}
        Phantom: standing = CT shape moved rigidly (``ct_is_truth``); posture: the CT is
        supine (:data:`~spinereport.sim.spine.SUPINE`, 60 % of the scoliosis, 70 % of the
        axial rotation), the standing shape differs. The standing shape is
        :data:`~spinereport.sim.spine.STANDING` with its region totals jittered per seed
        (SD 3°; the supine one by 2°); the subject stands turned by a few degrees
        (SD 1°, 1°, 2.5° about X, Y, Z) and shifted by a few mm.
    scoliosis_deg, axial_rotation_deg : float
        Standing scoliosis (Cobb, deg) and apical axial rotation (deg).
    contour_noise_mm : float
        RMS 2-D displacement of the operator's contour picks, mm at the detector
        (isotropic; SD ``contour_noise_mm / sqrt(2)`` per image axis).
    centre_noise_mm : float
        SD per image axis of the body-centre picks, mm at the detector.
    marker_noise_px : float
        SD of the marker detections, pixels (conventional).
    detections : bool
        Write marker detections to calibration.json (else the program must find them).
    anatomy : {"procedural", "mean-lumbar"}
        ``mean-lumbar`` uses the real mean shapes for L2-L5, procedural elsewhere.
    n_contour : int
        Contour points per view per level.
    pixel_mm : float, optional
        Detector pixel size (default: the paper's, 1/5.6 mm EOS, 0.2 mm conventional);
        coarser pixels make small, fast cases.
    ct_noise_hu : float
        SD of the CT noise the models are segmented from.
    threshold_hu : float
        Bone threshold of the segmentation. 400 HU puts the simulated models about
        0.1 mm outside the true surface (226 HU, the usual default for real CTs, about
        0.2 mm with this phantom's 1300 HU cortex).
    step_mm : float
        DRR ray-marching step.
    name : str, optional
        Case name in case.toml (default the directory's name).
    models : {"threshold", "ct", "true"}
        How the case's models are made: the paper's threshold of the phantom CT, ``spinereport
        models`` on the clinical CT, or the true surfaces.
    ct_protocol : str
        The clinical CT's protocol, a key of :data:`~spinereport.sim.volume.CT_PROTOCOLS`
        (used by ``models="ct"`` and ``write_ct``).
    bone_density : str
        Its bone, a key of :data:`~spinereport.sim.volume.BONE_DENSITIES`: ``young``
        (cancellous 250-300 HU), ``adult`` (150-200) or ``osteoporotic`` (60-120).
    write_ct : bool
        Also write the clinical CT (``ct/ct.nii.gz``, int16 HU, RAS affine) and its label map
        (``ct/labels.nii.gz``, TotalSegmentator v2 values, ribs included) into the case, as
        input for ``spinereport models`` (tens of MB for a full spine at thin slices).
    overwrite : bool
        Replace an existing ``out_dir``.
    world : {"clean", "clinic"}
        ``clean``: today's kind world (the caricature vertebrae, an analytic torso, a
        monochromatic beam, clicks on the true outline). ``clinic``: a world as hard as
        the clinic (:mod:`.clinic`): every level C1-L5 of one simulated patient
        (:func:`~spinereport.sim.anatomy.patient_anatomy`; the varied real mean shapes
        for L2-L5 with ``anatomy="mean-lumbar"``), a torso with ribs, shoulders, arms,
        pelvis and organs (:mod:`.torso`), the clinic's beam and detector
        (:mod:`.detector`), a user's marker rig (:mod:`.rigs`) and operators who pick
        what they see (:mod:`.operator`). The contour and centre noise arguments are
        the clean world's; the clinic's operators have their own.
    operators : int
        How many operators (clinic world) or draws of the one operator (clean world)
        pick the case; the first one's points are ``points.json`` (in the clean world
        exactly as with one), the others' ``operators/points-02.json``, ... (same
        format).
    rig : str, optional
        Clinic world, rotating table: one of :data:`~spinereport.sim.rigs.RIGS`
        (default ``"oblique"``, the clean world's panels), built as a user would from
        the seed.
    visible_mm : float
        Clinic world: the thickness of the vertebra's own shadow (mm of bone, blurred by
        the detector) that the operators see as its edge
        (:func:`~spinereport.sim.operator.visible_outline`).
    operators_without : sequence of str
        Clinic world: habits the operators are drawn without (keys of
        :data:`~spinereport.sim.operator.HABITS`: ``bias``, ``slips``, ``corners``,
        ``centres``), to measure what each costs.
    arms : {"forward", "clavicles"}, optional
        Clinic world: the standing arm position (default: drawn from the seed; the
        rotating table's subject holds the clavicles).

    Returns
    -------
    Path
        ``out_dir``.
    """
    import cv2
    import trimesh

    from ..ctmodels import surface_from_volume
    from . import drr
    from .operator import detect_markers
    from .volume import BONE_DENSITIES, CT_PROTOCOLS, vertebra_subvolume

    t_start = time.perf_counter()
    if modality not in ("eos", "conventional"):
        raise ValueError(f"modality must be 'eos' or 'conventional', got {modality!r}")
    if mode not in ("phantom", "posture"):
        raise ValueError(f"mode must be 'phantom' or 'posture', got {mode!r}")
    for nm, v in (("contour_noise_mm", contour_noise_mm), ("centre_noise_mm", centre_noise_mm),
                  ("marker_noise_px", marker_noise_px), ("ct_noise_hu", ct_noise_hu)):
        if not (v >= 0):
            raise ValueError(f"{nm} must be >= 0, got {v}")
    if not (0 <= abs(scoliosis_deg) <= 45) or not (abs(axial_rotation_deg) <= 30):
        raise ValueError("scoliosis_deg must be within ±45 and axial_rotation_deg within ±30")
    if n_contour < 6:
        raise ValueError("n_contour must be at least 6")
    if models not in ("threshold", "ct", "true"):
        raise ValueError(f"models must be 'threshold', 'ct' or 'true', got {models!r}")
    if ct_protocol not in CT_PROTOCOLS:
        raise ValueError(f"ct_protocol must be one of {sorted(CT_PROTOCOLS)}, got {ct_protocol!r}")
    if bone_density not in BONE_DENSITIES:
        raise ValueError(f"bone_density must be one of {sorted(BONE_DENSITIES)}, got {bone_density!r}")
    if world not in WORLDS:
        raise ValueError(f"world must be one of {WORLDS}, got {world!r}")
    if not (isinstance(operators, (int, np.integer)) and operators >= 1):
        raise ValueError(f"operators must be a positive integer, got {operators!r}")
    if world == "clean" and (rig is not None or arms is not None or operators_without):
        raise ValueError("rig, arms and operators_without belong to the clinic world (world='clinic')")
    if world == "clinic":
        from .operator import check_habits
        from .rigs import RIGS
        from .torso import ARM_POSITIONS

        operators_without = check_habits(operators_without)
        if rig is not None and rig not in RIGS:
            raise ValueError(f"rig must be one of {RIGS}, got {rig!r}")
        if arms is not None and arms not in ARM_POSITIONS:
            raise ValueError(f"arms must be one of {ARM_POSITIONS}, got {arms!r}")
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (use overwrite=True)")
    lv_names = parse_levels(levels)
    recipe = dict(modality=modality, levels=lv_names, seed=int(seed), mode=mode,
                  scoliosis_deg=float(scoliosis_deg), axial_rotation_deg=float(axial_rotation_deg),
                  contour_noise_mm=float(contour_noise_mm), centre_noise_mm=float(centre_noise_mm),
                  marker_noise_px=float(marker_noise_px), detections=bool(detections),
                  anatomy=anatomy, n_contour=int(n_contour), pixel_mm=pixel_mm,
                  ct_noise_hu=float(ct_noise_hu), threshold_hu=float(threshold_hu), step_mm=float(step_mm),
                  models=models, ct_protocol=ct_protocol, bone_density=bone_density,
                  world=world, operators=int(operators), rig=rig, arms=arms,
                  **({"visible_mm": float(visible_mm)} if visible_mm != VISIBLE_MM else {}),
                  **({"operators_without": list(operators_without)} if operators_without else {}))
    streams = np.random.SeedSequence(int(seed)).spawn(8)
    rng_post, rng_place, rng_ct, rng_cam, rng_img, rng_pick, rng_mark, rng_clinical = (
        np.random.default_rng(s) for s in streams)
    clinic_rngs = None
    if world == "clinic":       # the clinic's own streams, spawned from the one the clean world leaves unused
        clinic_rngs = dict(zip(("patient", "torso", "detector", "operators", "rig"),
                               (np.random.default_rng(q) for q in streams[7].spawn(5))))
    times = {}

    def log(msg):
        if verbose:
            print(f"[{time.perf_counter() - t_start:6.1f} s] {out.name}: {msg}", file=sys.stderr)

    # 1. anatomy --------------------------------------------------------------
    t = time.perf_counter()
    all_verts = None
    if world == "clean":
        verts = _anatomy(lv_names, anatomy)
    else:
        from .clinic import patient_vertebrae

        all_verts = patient_vertebrae(lv_names, anatomy, rng=clinic_rngs["patient"])
        verts = {lv: all_verts[lv] for lv in lv_names}
    times["anatomy_s"] = time.perf_counter() - t
    log("anatomy")

    # 2. postures and poses ---------------------------------------------------
    standing = _jitter(replace(STANDING, scoliosis_deg=scoliosis_deg, axial_rotation_deg=axial_rotation_deg),
                       rng_post, 3.0)
    if mode == "phantom":
        ct_posture = standing
    else:
        ct_posture = _jitter(replace(SUPINE, scoliosis_deg=0.6 * scoliosis_deg,
                                     axial_rotation_deg=0.7 * axial_rotation_deg), rng_post, 2.0)
    stack = verts if all_verts is None else all_verts         # the clinic stacks the patient's own levels
    S_ct = {lv: T for lv, T in spine_poses(stack, ct_posture).items() if lv in verts}
    S_st = {lv: T for lv, T in spine_poses(stack, standing).items() if lv in verts}
    # CT placement: spine along the CT z axis around z = 0
    zmid = np.mean([S_ct[lv][2, 3] for lv in lv_names])
    G_ct = _rigid([0.0, 0.0, 0.0], [0.0, -30.0, -zmid + 0.0])
    A = {lv: G_ct @ S_ct[lv] for lv in lv_names}                 # anatomical local -> CT
    d = CONVENTIONAL_DEFAULTS if modality == "conventional" else EOS_DEFAULTS
    if world == "clinic":
        from .clinic import CLINIC_PLACEMENT

        d = dict(d, **CLINIC_PLACEMENT[modality])
    ymean = np.mean([S_st[lv][1, 3] for lv in lv_names])
    rot = rng_place.normal(0.0, [1.0, 1.0, 2.5])
    G_w = _rigid(rot, [rng_place.normal(0, 3.0), d["spine_y_mm"] - ymean + rng_place.normal(0, 3.0),
                       d["l5_height_mm"]])
    W = {lv: G_w @ S_st[lv] for lv in lv_names}                  # anatomical local -> world
    if mode == "phantom":
        G = G_w @ np.linalg.inv(G_ct)
        W = {lv: G @ A[lv] for lv in lv_names}                   # exactly rigid
    frames, truth = {}, {}
    for lv in lv_names:
        L = np.eye(4)
        L[:3, 3] = A[lv][:3, 3]                                  # RAS axes, body centroid
        frames[lv] = L
        truth[lv] = W[lv] @ np.linalg.inv(A[lv]) @ L

    # 3. CT and models --------------------------------------------------------
    t = time.perf_counter()
    subvols, model_meshes, true_ct = {}, {}, {}
    for lv in lv_names:
        v = verts[lv]
        Vct = v.vertices @ A[lv][:3, :3].T + A[lv][:3, 3]
        true_ct[lv] = (Vct, v.faces)
        sv = vertebra_subvolume(lv, Vct, v.faces)
        if models == "threshold":
            noisy = sv.hu + rng_ct.normal(0.0, ct_noise_hu, sv.hu.shape).astype(np.float32)
            model_meshes[lv] = surface_from_volume(noisy, sv.affine, threshold=threshold_hu)
        elif models == "true":
            model_meshes[lv] = (Vct, v.faces)
        subvols[lv] = sv
    clinical = None
    if models == "ct" or write_ct:
        clinical = _clinical_ct(true_ct, A, CT_PROTOCOLS[ct_protocol], BONE_DENSITIES[bone_density], rng_clinical)
        log(f"clinical CT ({ct_protocol}, {bone_density} bone)")
    models_json = None
    if models == "ct":
        model_meshes, models_json = _models_from_ct(clinical, lv_names)
    times["ct_and_models_s"] = time.perf_counter() - t
    log("CT and models")

    # 4. cameras and radiographs ---------------------------------------------
    px = float(pixel_mm) if pixel_mm is not None else d["pixel_mm"]
    if not px > 0:
        raise ValueError("pixel_mm must be positive")
    Wd, Hd = int(round(d["width_mm"] / px)), int(round(d["height_mm"] / px))
    spacing = (px, px)
    markers, cam_desc = {}, {}
    if modality == "eos":
        cams = {v: EOSView(v, d["source_to_detector_mm"], d["source_to_isocenter_mm"], (Wd - 1) / 2, Hd, spacing)
                for v in ("frontal", "lateral")}
    else:
        cams, cam_desc = conventional_cameras(
            rng_cam, (Hd, Wd), px, source_to_detector_mm=d["source_to_detector_mm"],
            table_axis_to_detector_mm=d["table_axis_to_detector_mm"],
            detector_centre_height_mm=d["detector_centre_height_mm"])
        markers = marker_panels()
    if world == "clinic":
        from . import clinic

        t = time.perf_counter()
        shot = clinic.radiographs(
            cams, (Hd, Wd), spacing, modality=modality, levels=lv_names, all_vertebrae=all_verts,
            standing=standing, G_w=G_w, W=W, A=A, subvols=subvols, step_mm=step_mm, rig=rig, arms=arms,
            rngs=clinic_rngs, log=log)
        images, markers = shot.images, shot.markers
        times["drr_s"] = time.perf_counter() - t
    else:
        # the torso follows the whole C1-L5 spine of the standing posture, whatever is simulated
        from .anatomy import morphometry

        chain = {lv: verts.get(lv) or Vertebra(lv, None, None, morphometry(lv).vbh, morphometry(lv).disc)
                 for lv in PROCEDURAL_LEVELS}
        S_chain = spine_poses(chain, standing)
        spine_world = {lv: (G_w @ S_chain[lv])[:3, 3] for lv in PROCEDURAL_LEVELS}
        solids = torso_solids(spine_world)
        t = time.perf_counter()
        images = {}
        for view, cam in cams.items():
            img = drr.line_integrals((Hd, Wd))
            drr.add_solids(img, cam, solids)
            for lv in lv_names:
                sv = subvols[lv]
                mu = np.maximum(sv.hu - HU_SOFT, 0.0) * (MU_W / 1000.0)
                drr.add_volume(img, cam, mu, sv.affine, W[lv] @ np.linalg.inv(A[lv]), step_mm=step_mm)
            if markers:
                balls = [drr.Solid("ellipsoid", tuple(c), (BALL_RADIUS_MM,) * 3, MU_STEEL) for c in markers.values()]
                drr.add_solids(img, cam, balls, supersample=4)
            images[view] = drr.radiograph(img, spacing, rng=rng_img, blur_mm=d["blur_mm"], photons=d["photons"])
            log(f"DRR {view}")
        times["drr_s"] = time.perf_counter() - t

    # 5. the operator -------------------------------------------------------
    points = {}
    extra_points, operator_params = [], []
    if world == "clinic":
        t = time.perf_counter()
        draws = clinic.operator_points(shot, cams, spacing, levels=lv_names, W=W, verts=verts, n=operators,
                                       rng=clinic_rngs["operators"], visible_mm=visible_mm,
                                       without=tuple(operators_without))
        points = draws[0].points
        extra_points = [dr.points for dr in draws[1:]]
        operator_params = [dr.operator.to_json() for dr in draws]
        times["operators_s"] = time.perf_counter() - t
    else:
        points = _clean_picks(verts, W, cams, spacing, lv_names, rng_pick, n_contour=n_contour,
                              contour_noise_mm=contour_noise_mm, centre_noise_mm=centre_noise_mm)
        if operators > 1:
            # more draws of the same operator, from a stream of their own (points.json stays as it was)
            extra_points = _clean_draws(verts, W, cams, spacing, lv_names, operators - 1, streams[7],
                                        n_contour=n_contour, contour_noise_mm=contour_noise_mm,
                                        centre_noise_mm=centre_noise_mm)
    calibration = None
    if modality == "conventional":
        calibration = {"markers": markers}
        if detections:
            for view, cam in cams.items():
                calibration[view] = detect_markers(cam, markers, rng=rng_mark, noise_px=marker_noise_px)
                if world == "clinic":     # a user's rig can reach beyond the image
                    calibration[view] = {k: c for k, c in calibration[view].items()
                                         if 0 <= c[0] <= Wd - 1 and 0 <= c[1] <= Hd - 1}

    # 6. write ------------------------------------------------------------------
    with new_case_directory(out) as tmp:
        (tmp / "models").mkdir()
        if write_ct:
            _write_ct(tmp / "ct", clinical)
        for lv, (V, F) in model_meshes.items():
            trimesh.Trimesh(V, F, process=False).export(str(tmp / "models" / f"{lv}.stl"))
        if models_json is not None:
            (tmp / "models" / "models.json").write_text(json.dumps(models_json, indent=1, allow_nan=False))
        for view, im in images.items():
            if not cv2.imwrite(str(tmp / f"{view}.png"), im):
                raise OSError(f"cannot write {view}.png")
        _dump(tmp / "frames.json", {**{lv: F.tolist() for lv, F in frames.items()},
                                    "anatomical": {lv: A[lv].tolist() for lv in lv_names}})
        _dump(tmp / "truth.json", {lv: T.tolist() for lv, T in truth.items()})
        _dump(tmp / "points.json", points)
        if extra_points:
            (tmp / "operators").mkdir()
            for k, pts in enumerate(extra_points, start=2):
                _dump(tmp / "operators" / f"points-{k:02d}.json", pts)
        if calibration is not None:
            _dump(tmp / "calibration.json", calibration)
        (tmp / "case.toml").write_text(_case_toml(name or out.name, modality, spacing, d, mode))
        times["total_s"] = time.perf_counter() - t_start
        _dump(tmp / "simulation.json", {
            "generator": "spinereport.sim.simulate", "sim_version": SIM_VERSION, "recipe": recipe, "recipe_hash": recipe_hash(recipe),
            "standing_posture": asdict(standing), "ct_posture": asdict(ct_posture),
            "image_shape": [Hd, Wd], "cameras": cam_desc, "seconds": times,
            "anatomical_pose_world": {lv: W[lv].tolist() for lv in lv_names},
            "anatomical_pose_ct": {lv: A[lv].tolist() for lv in lv_names},
            **({"world": "clinic", "clinic": {**shot.description, "operators": operator_params}}
               if world == "clinic" else {})})
    log("written")
    return out


def _clean_picks(verts, W, cams, spacing, levels, rng, *, n_contour, contour_noise_mm, centre_noise_mm) -> dict:
    """The clean world's operator: per level and view, contour points sampled on the true
    outline with noise and a body centre with noise (points.json's content; pixels)."""
    from ..models import mesh_edges
    from .operator import pick_centre, pick_contour

    pts = {}
    for lv in levels:
        v = verts[lv]
        Vw = v.vertices @ W[lv][:3, :3].T + W[lv][:3, 3]
        e = mesh_edges(v.faces)
        pts[lv] = {}
        for view, cam in cams.items():
            cont = pick_contour(cam.project(Vw), v.faces, spacing, rng=rng, n_points=n_contour,
                                noise_mm=contour_noise_mm, edges=e)
            cen = pick_centre(cam, W[lv][:3, 3], spacing, rng=rng, noise_mm=centre_noise_mm)
            pts[lv][view] = {"center": [float(x) for x in cen], "contour": [[float(a), float(b)] for a, b in cont]}
    return pts


def _clean_draws(verts, W, cams, spacing, levels, n, stream, *, n_contour, contour_noise_mm, centre_noise_mm):
    """``n`` more draws of the clean world's operator (for Table 1 over draws)."""
    rng = np.random.default_rng(np.random.SeedSequence(stream.entropy, spawn_key=(*stream.spawn_key, 5)))
    return [_clean_picks(verts, W, cams, spacing, levels, rng, n_contour=n_contour,
                         contour_noise_mm=contour_noise_mm, centre_noise_mm=centre_noise_mm) for _ in range(n)]



def _clinical_ct(true_ct: dict, A: dict, protocol, density, rng):
    """The clinical CT of the whole spine (:func:`.volume.clinical_ct`), with the thoracic
    rib heads and necks placed by each level's anatomical pose ``A`` (local -> CT)."""
    from ..ctmodels import TOTALSEGMENTATOR_V2_INV
    from .anatomy import rib_capsules
    from .volume import clinical_ct

    ribs = {}
    for lv in true_ct:
        R, t = A[lv][:3, :3], A[lv][:3, 3]
        ribs[lv] = [(R @ a + t, R @ b + t, r) for a, b, r in rib_capsules(lv)]
    return clinical_ct(true_ct, protocol=protocol, density=density, rng=rng,
                       label_values={lv: TOTALSEGMENTATOR_V2_INV[lv] for lv in true_ct}, ribs=ribs)


def _models_from_ct(clinical, lv_names) -> tuple[dict, dict]:
    """Every level's model from the clinical CT and its labels, as ``spinereport models``
    makes it (default options), and the ``models.json`` it writes beside them."""
    from ..ctmodels import TOTALSEGMENTATOR_V2_INV, ModelsOptions, build_level, models_document

    out, built = {}, {}
    labelled = clinical.labels > 0
    for lv in lv_names:
        mask = clinical.labels == TOTALSEGMENTATOR_V2_INV[lv]
        res = build_level(clinical.hu, clinical.affine, mask, lv, others=labelled & ~mask)
        if res.status != "ok":
            raise RuntimeError(f"simulated {lv}: spinereport models failed: {res.reason}")
        out[lv], built[lv] = (res.vertices, res.faces), res
    doc = models_document(built, ct="ct/ct.nii.gz", labels="ct/labels.nii.gz", shape=clinical.hu.shape,
                          affine=clinical.affine, options=ModelsOptions())
    return out, doc


def _write_ct(directory: Path, clinical):
    """The clinical CT (int16 HU) and its label map (uint8, TotalSegmentator v2 values), NIfTI."""
    import nibabel as nib

    directory.mkdir()
    hu = np.clip(np.rint(clinical.hu), -1024, 3071).astype(np.int16)
    nib.save(nib.Nifti1Image(hu, clinical.affine), str(directory / "ct.nii.gz"))
    nib.save(nib.Nifti1Image(clinical.labels, clinical.affine), str(directory / "labels.nii.gz"))


@contextmanager
def new_case_directory(out: Path):
    """A temporary directory beside ``out`` that replaces ``out`` when the block ends
    without an error and is removed when it does not: a case is never half-written."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _dump(path, data):
    path.write_text(json.dumps(data, indent=1))


def _case_toml(name, modality, spacing, d, mode) -> str:
    lines = [f'name = "{name}"', f'modality = "{modality}"', "", "[images]",
             'frontal = "frontal.png"', 'lateral = "lateral.png"',
             f"pixel_spacing_mm = [{spacing[0]:.9g}, {spacing[1]:.9g}]", "", "[models]",
             'dir = "models"', 'space = "RAS"', ""]
    if modality == "eos":
        lines += ["[eos]", f"source_to_detector_mm = {d['source_to_detector_mm']:.1f}",
                  f"source_to_isocenter_mm = {d['source_to_isocenter_mm']:.1f}", ""]
    else:
        lines += ["[conventional]", 'calibration = "calibration.json"',
                  f"source_to_detector_mm = {d['source_to_detector_mm']:.1f}",
                  f"table_axis_to_detector_mm = {d['table_axis_to_detector_mm']:.1f}", ""]
    lines += ["[validation]", 'truth = "truth.json"']
    if mode == "phantom":
        lines.append("ct_is_truth = true")
    return "\n".join(lines) + "\n"


def recipe_hash(recipe: dict) -> str:
    """A short stable hash of a simulation recipe."""
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ command line

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``spinereport simulate``."""
    parser.add_argument("out_case", help="case directory to write")
    parser.add_argument("--modality", choices=("eos", "conventional"), required=True)
    parser.add_argument("--levels", default="C3-L5", help="e.g. C3-L5, C1-L5, L1-L5, T11,T12")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", choices=("phantom", "posture"), default="phantom",
                        help="phantom: the CT's relative positions are the truth; posture: standing differs")
    parser.add_argument("--scoliosis", type=float, default=0.0, metavar="DEG", help="Cobb angle")
    parser.add_argument("--axial-rotation", type=float, default=0.0, metavar="DEG",
                        help="axial rotation of the apical vertebra")
    parser.add_argument("--contour-noise-mm", type=float, default=0.5,
                        help="RMS 2-D displacement of the contour picks, mm at the detector")
    parser.add_argument("--centre-noise-mm", type=float, default=2.0,
                        help="SD per image axis of the body-centre picks, mm at the detector")
    parser.add_argument("--marker-noise-px", type=float, default=0.3,
                        help="SD per image axis of the marker detections, pixels")
    parser.add_argument("--no-detections", action="store_true",
                        help="leave the marker detections out of calibration.json")
    parser.add_argument("--anatomy", choices=("procedural", "mean-lumbar"), default="procedural")
    parser.add_argument("--contour-points", type=int, default=20)
    parser.add_argument("--pixel-mm", type=float, default=None,
                        help="detector pixel size (default the paper's); coarser is faster")
    parser.add_argument("--models", choices=("threshold", "ct", "true"), default="threshold",
                        help="threshold: the paper's bone threshold of a phantom CT (default); ct: "
                             "spinereport models on the clinical CT; true: the true surfaces")
    parser.add_argument("--ct-protocol", default="spine-1.0",
                        help="clinical CT protocol: thin-0.6, spine-1.0, iso-1.5, chest-2.5, abdomen-3.0")
    parser.add_argument("--bone-density", choices=("young", "adult", "osteoporotic"), default="adult",
                        help="cancellous bone of the clinical CT")
    parser.add_argument("--world", choices=WORLDS, default="clean",
                        help="clean: the kind world of caricature anatomy and exact clicks; clinic: ribs, "
                             "organs, the clinic's beam, detector, rigs and operators")
    parser.add_argument("--operators", type=int, default=1,
                        help="operators (clinic) or draws of the operator (clean) picking the case: "
                             "points.json, operators/points-NN.json")
    parser.add_argument("--rig", default=None, help="clinic world, rotating table: the marker rig "
                                                    "(oblique, facing-edge-on, corner, cage)")
    parser.add_argument("--arms", default=None, choices=("forward", "clavicles"),
                        help="clinic world: the standing arm position (default drawn from the seed)")
    parser.add_argument("--write-ct", action="store_true",
                        help="also write the clinical CT and its labels (ct/*.nii.gz) into the case")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--quiet", action="store_true")


def run(args) -> int:
    """Run ``spinereport simulate``: 0 on success, 2 for bad arguments."""
    try:
        out = simulate_case(
            args.out_case, modality=args.modality, levels=args.levels, seed=args.seed, mode=args.mode,
            scoliosis_deg=args.scoliosis, axial_rotation_deg=args.axial_rotation,
            contour_noise_mm=args.contour_noise_mm, centre_noise_mm=args.centre_noise_mm,
            marker_noise_px=args.marker_noise_px, detections=not args.no_detections,
            anatomy=args.anatomy, n_contour=args.contour_points, pixel_mm=args.pixel_mm,
            models=args.models, ct_protocol=args.ct_protocol, bone_density=args.bone_density,
            write_ct=args.write_ct, overwrite=args.overwrite, verbose=not args.quiet,
            world=args.world, operators=args.operators, rig=args.rig, arms=args.arms)
    except (ValueError, FileExistsError) as exc:
        print(f"spinereport simulate: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


def main(argv=None) -> int:
    """``python -m spinereport.sim.simulate`` (the same as ``spinereport simulate``)."""
    ap = argparse.ArgumentParser(prog="spinereport simulate", description=__doc__.split("\n")[0])
    add_arguments(ap)
    return run(ap.parse_args(argv))


# ------------------------------------------------------------------ demo cases

_DEMO_KEYS = {"modality", "levels", "seed", "mode", "scoliosis_deg", "axial_rotation_deg",
              "contour_noise_mm", "centre_noise_mm", "marker_noise_px", "detections", "anatomy",
              "n_contour", "pixel_mm", "models", "ct_protocol", "bone_density", "world", "operators", "rig",
              "arms"}


def ensure_demo_cases(cases_dir, *, recipe_file=None, verbose: bool = False, jobs: int | None = None) -> list[Path]:
    """Generate every demo case of the recipes that is missing or stale (another recipe,
    or written by another :data:`SIM_VERSION`).

    Parameters
    ----------
    cases_dir : path
        Each case ``<name>`` is written to ``cases_dir/<name>/`` (created if needed).
    recipe_file : path, optional
        A TOML file of ``[[case]]`` tables (the keyword arguments of :func:`simulate_case`
        and a ``name``); default the recipes shipped in the package
        (``spinereport/data/demo.toml``).
    jobs : int, optional
        Cases simulated at once, each in its own process (default: the number of CPUs;
        1 simulates them here, one after another).

    Returns
    -------
    list of Path
        Every demo case directory, generated or already there.
    """
    cdir = Path(cases_dir)
    if recipe_file is None:
        from ..data import DEMO_RECIPE, files

        rf = files() / DEMO_RECIPE
        cfg = tomllib.loads(rf.read_text(encoding="utf-8"))
    else:
        rf = Path(recipe_file)
        with open(rf, "rb") as fh:
            cfg = tomllib.load(fh)
    out, todo = [], []
    for entry in cfg.get("case", []):
        entry = dict(entry)
        name = entry.pop("name", None)
        if not name:
            raise ValueError(f"{rf}: every [[case]] needs a name")
        unknown = set(entry) - _DEMO_KEYS
        if unknown:
            raise ValueError(f"{rf}: case {name}: unknown keys {sorted(unknown)}")
        path = cdir / name
        if not _up_to_date(path, entry):
            todo.append((path, dict(entry, name=name, overwrite=True, verbose=verbose)))
        out.append(path)
    if todo:
        cdir.mkdir(parents=True, exist_ok=True)
        if verbose:
            print(f"simulating demo cases: {', '.join(p.name for p, _ in todo)}", file=sys.stderr)
        workers = min(len(todo), jobs or os.cpu_count() or 1)
        if workers <= 1:
            for path, kw in todo:
                simulate_case(path, **kw)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
                for f in [ex.submit(simulate_case, path, **kw) for path, kw in todo]:
                    f.result()
    return out


def simulation_record(path) -> dict | None:
    """``simulation.json`` of the case at ``path`` when it is a whole case written by this
    :data:`SIM_VERSION`, else None: a demo or benchmark case written by another version
    of the simulator is simulated again."""
    path = Path(path)
    sj = path / "simulation.json"
    if not (path / "case.toml").is_file() or not sj.is_file():
        return None
    try:
        sim = json.loads(sj.read_text())
    except ValueError:
        return None
    if not isinstance(sim, dict) or sim.get("sim_version") != SIM_VERSION or "recipe" not in sim:
        return None
    return sim


def _up_to_date(path: Path, entry: dict) -> bool:
    sim = simulation_record(path)
    if sim is None:
        return False
    rec = sim["recipe"]
    want = dict(entry)
    if "levels" in want:
        want["levels"] = parse_levels(want["levels"])
    return all(rec.get(k) == v for k, v in want.items())


if __name__ == "__main__":
    raise SystemExit(main())
