"""New operator picks for an existing simulated case: click draws without a new simulation.

A simulated case keeps what its operator saw (``simulation.json``: the recipe, the image
size, the cameras of the conventional system and every level's true anatomical pose in
the world). :func:`redraw_points` picks again on the same true outlines with a new
random stream, as :func:`spinereport.sim.simulate.simulate_case` did (the same
:mod:`.operator` functions, the same noise unless told otherwise), so the radiographs,
models, frames and truth stay and only ``points.json`` changes. Draw ``k`` of a case is
deterministic from the case's seed and ``k``.

:func:`write_redrawn_case` writes such a case: every file of the original linked
(symbolic links), ``points.json`` new, ``simulation.json`` noting the draw.
"""
from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

from ..geometry import EOSView, PinholeView
from ..models import mesh_edges

__all__ = ["redraw_points", "write_redrawn_case", "true_anatomical_frames"]


def _sim(case_dir: Path) -> dict:
    p = Path(case_dir) / "simulation.json"
    if not p.is_file():
        raise ValueError(f"{case_dir}: no simulation.json (not a simulated case)")
    return json.loads(p.read_text())


def _cameras(sim: dict) -> dict:
    from .simulate import CONVENTIONAL_DEFAULTS, EOS_DEFAULTS

    rec = sim["recipe"]
    H, W = sim["image_shape"]
    if rec["modality"] == "eos":
        d = EOS_DEFAULTS
        px = float(rec["pixel_mm"]) if rec.get("pixel_mm") is not None else d["pixel_mm"]
        return {v: EOSView(v, d["source_to_detector_mm"], d["source_to_isocenter_mm"], (W - 1) / 2, H, (px, px))
                for v in ("frontal", "lateral")}
    d = CONVENTIONAL_DEFAULTS
    return {v: PinholeView(np.asarray(sim["cameras"][v]["P"], dtype=np.float64)) for v in ("frontal", "lateral")}


def _spacing(sim: dict) -> tuple[float, float]:
    from .simulate import CONVENTIONAL_DEFAULTS, EOS_DEFAULTS

    rec = sim["recipe"]
    d = EOS_DEFAULTS if rec["modality"] == "eos" else CONVENTIONAL_DEFAULTS
    px = float(rec["pixel_mm"]) if rec.get("pixel_mm") is not None else d["pixel_mm"]
    return (px, px)


def true_anatomical_frames(case_dir) -> dict:
    """The true anatomical frame of every level of a simulated case, in the models' (CT)
    space: level -> 4×4 local-anatomical → model (RAS), from ``simulation.json``.

    The frames a simulated case gives in ``frames.json`` have the CT's axes, not the
    vertebra's own (in posture mode the CT is supine and every vertebra is inclined in
    it); these are what the frames.json ``anatomical`` key holds for a real CT.
    """
    sim = _sim(Path(case_dir))
    return {lv: np.asarray(T, dtype=np.float64) for lv, T in sim["anatomical_pose_ct"].items()}


@functools.lru_cache(maxsize=4)
def _true_surfaces(levels: tuple, anatomy: str) -> dict:
    """The simulator's true surfaces (deterministic; kept for the next draw of a case)."""
    from .simulate import _anatomy

    verts = _anatomy(list(levels), anatomy)
    return {lv: (v, mesh_edges(v.faces)) for lv, v in verts.items()}


def redraw_points(case_dir, *, seed: int, contour_noise_mm: float | None = None,
                  centre_noise_mm: float | None = None, n_contour: int | None = None) -> dict:
    """New picks for a simulated case, in ``points.json``'s layout.

    Parameters
    ----------
    case_dir : path
        A case written by :func:`spinereport.sim.simulate.simulate_case`.
    seed : int
        The draw; with the case's own seed it makes the random stream.
    contour_noise_mm, centre_noise_mm, n_contour : optional
        As :func:`~spinereport.sim.simulate.simulate_case`'s (default: the case's).

    Returns
    -------
    dict level -> view -> {"center": [c, r], "contour": [[c, r], ...]}
    """
    from .operator import pick_centre, pick_contour

    sim = _sim(Path(case_dir))
    rec = sim["recipe"]
    noise = rec["contour_noise_mm"] if contour_noise_mm is None else float(contour_noise_mm)
    cnoise = rec["centre_noise_mm"] if centre_noise_mm is None else float(centre_noise_mm)
    n = rec["n_contour"] if n_contour is None else int(n_contour)
    cams = _cameras(sim)
    spacing = _spacing(sim)
    surfaces = _true_surfaces(tuple(rec["levels"]), rec["anatomy"])
    rng = np.random.default_rng(np.random.SeedSequence([int(rec["seed"]), int(seed), 0x5EED]))
    out = {}
    for lv in rec["levels"]:
        W = np.asarray(sim["anatomical_pose_world"][lv], dtype=np.float64)
        v, e = surfaces[lv]
        Vw = v.vertices @ W[:3, :3].T + W[:3, 3]
        out[lv] = {}
        for view, cam in cams.items():
            cont = pick_contour(cam.project(Vw), v.faces, spacing, rng=rng, n_points=n, noise_mm=noise, edges=e)
            cen = pick_centre(cam, W[:3, 3], spacing, rng=rng, noise_mm=cnoise)
            out[lv][view] = {"center": [float(x) for x in cen], "contour": [[float(a), float(b)] for a, b in cont]}
    return out


def write_redrawn_case(case_dir, out_dir, *, seed: int, overwrite: bool = False, **kw) -> Path:
    """A copy of a simulated case with new picks (:func:`redraw_points`): the other files
    are symbolic links to the original's. Written atomically; returns ``out_dir``."""
    src, out = Path(case_dir).resolve(), Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (use overwrite=True)")
    from .simulate import new_case_directory

    points = redraw_points(src, seed=seed, **kw)
    with new_case_directory(out) as tmp:
        for p in src.iterdir():
            if p.name in ("points.json", "simulation.json"):
                continue
            os.symlink(p, tmp / p.name)
        (tmp / "points.json").write_text(json.dumps(points, indent=1))
        sim = _sim(src)
        sim["redrawn"] = {"from": str(src), "draw": int(seed), **{k: v for k, v in kw.items() if v is not None}}
        (tmp / "simulation.json").write_text(json.dumps(sim, indent=1))
    return out
