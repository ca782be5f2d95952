"""Case reading and validation (``CASE_FORMAT.md``, "Layout" to "truth.json").

:func:`read_case` turns a case directory into a :class:`Case`: radiographs as float32
arrays, models in their local frames, picked points, calibration markers and truth.
It never writes into the case directory.

Two kinds of problem:

* a problem with the case as a whole (no case.toml, unknown modality, unreadable
  radiograph, no pixel spacing, ...) raises :class:`CaseError`, whose message names the
  file and field; the command line maps it to exit status 2;
* a problem with one level (broken mesh, too few contour points, NaN or out-of-image
  points) is kept in ``Case.level_problems[level]`` so that level is reported ``failed``
  with the reason while the others are fitted.
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .interrupt import reraise_if_stopping
from .levels import DEFAULT_REFERENCES, LEVELS, REGIONS, sort_levels
from .models import LPS_TO_RAS, MeshError, VertebraModel, body_frame, load_mesh_with_edges, scale_problem

__all__ = ["VIEWS", "MIN_CONTOUR_POINTS", "CaseError", "Picks", "Case", "read_case", "read_image"]

VIEWS = ("frontal", "lateral")
MIN_CONTOUR_POINTS = 6
MODEL_EXTENSIONS = (".stl", ".ply", ".obj")


class CaseError(Exception):
    """The case cannot be read; the message names the file and the field."""


@dataclass(frozen=True)
class Picks:
    """Points picked on one view for one level, pixels ``[column, row]``.

    ``center`` is ``(2,)`` (NaN where absent), ``contour`` ``(n, 2)``.
    """

    center: np.ndarray
    contour: np.ndarray


@dataclass
class Case:
    """Everything read from a case directory.

    Attributes
    ----------
    root : Path
    name, modality : str
    spacing_mm : (float, float)
        ``[s_row, s_col]`` at the detector, mm per pixel.
    images : dict view -> (H, W) float32
        Raw radiograph values, bone brighter.
    image_files : dict view -> Path
    eos : dict
        ``source_to_detector_mm``, ``source_to_isocenter_mm`` and the centre columns
        (EOS only).
    markers : dict id -> (3,) array, world mm (conventional only)
    detections : dict view -> dict id -> (2,) array; an empty dict where the case has none
    models : dict level -> VertebraModel (RAS, local frame)
    points : dict level -> dict view -> Picks
    truth : dict level -> (4, 4) world pose of the local frame, or empty
    ct_is_truth : bool
    references : dict region -> level
    level_problems : dict level -> str
        Why a level cannot be fitted, for levels that cannot.
    centre_only : set of str
        Levels with both body centres but fewer than :data:`MIN_CONTOUR_POINTS` contour
        points in a view: fitted from the images alone (centre-only mode).
    ct : dict level -> :class:`~spinereport.ctinput.CTLevel`
        The case's CT cropped to each labelled level (``[ct]``; empty without it).
    ct_files : dict
        ``volume`` and ``labels`` paths of ``[ct]`` (empty without it).
    frames_given : set of str
        Levels whose frame came from frames.json.
    anatomical : dict level -> (4, 4) float64
        Anatomical local frames (X right, Y anterior, Z cranial of the vertebra itself,
        origin at its body centroid) from frames.json's ``"anatomical"``: local-anatomical
        → model (CT RAS; LPS files converted), for levels with a model; empty otherwise.
    same_ct : bool
        Whether every model is in one CT space (``[models] same_ct``, default true), so
        that the models' frames are the supine spine.
    models_ct_spacing_mm : (float, float, float) or None
        Voxel size (x, y, z; mm) of the CT the models were made from, where the models
        directory holds the ``models.json`` of ``spinereport models``; None otherwise.
    warnings : list of str
    """

    root: Path
    name: str
    modality: str
    spacing_mm: tuple[float, float]
    images: dict
    image_files: dict
    eos: dict = field(default_factory=dict)
    markers: dict = field(default_factory=dict)
    detections: dict = field(default_factory=dict)
    calibration_hints: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)
    points: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)
    ct_is_truth: bool = False
    references: dict = field(default_factory=lambda: dict(DEFAULT_REFERENCES))
    level_problems: dict = field(default_factory=dict)
    centre_only: set = field(default_factory=set)
    ct: dict = field(default_factory=dict)
    ct_files: dict = field(default_factory=dict)
    frames_given: set = field(default_factory=set)
    anatomical: dict = field(default_factory=dict)
    same_ct: bool = True
    models_ct_spacing_mm: tuple | None = None
    warnings: list = field(default_factory=list)

    @property
    def levels(self) -> list[str]:
        """Every level with a model, an entry in points.json, or a problem; cranial first."""
        return sort_levels(set(self.models) | set(self.points) | set(self.level_problems))

    @property
    def fittable(self) -> list[str]:
        return [lv for lv in self.levels if lv not in self.level_problems]

    def image_shape(self, view: str) -> tuple[int, int]:
        return self.images[view].shape


# ---------------------------------------------------------------- helpers

def _fail(where: str, what: str):
    raise CaseError(f"{where}: {what}")


def _load_json(path: Path, where: str):
    if not path.is_file():
        _fail(where, f"file not found: {path.name}")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        _fail(path.name, f"not valid JSON ({exc})")
    except RecursionError:
        _fail(path.name, "not valid JSON (nested too deeply)")


def _leaves(value):
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _leaves(v)
    else:
        yield value


def _float_array(value) -> np.ndarray:
    """``value`` (nested lists of numbers) as float64; ValueError for anything else
    (strings, booleans, null, objects, ragged lists, integers beyond float range)."""
    try:
        for x in _leaves(value):
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ValueError(f"{_brief(x)} is not a number")
            if isinstance(x, int) and not _finite(x):
                raise ValueError(f"a number is out of range ({_short(x)})")
    except RecursionError:
        raise ValueError("nested too deeply") from None
    try:
        return np.asarray(value, dtype=np.float64)
    except OverflowError:
        raise ValueError("a number is out of range") from None


def _short(x) -> str:
    """A number for a message: huge integers by their number of digits."""
    s = str(x)
    return s if len(s) <= 20 else f"an integer of {len(s.lstrip('-'))} digits"


def _brief(value) -> str:
    s = repr(value)
    return s if len(s) <= 40 else s[:37] + "..."


def _bool(value, where: str) -> bool:
    """A TOML boolean; anything else (``"false"``, 0, 1) is an error, not a truth value."""
    if not isinstance(value, bool):
        _fail(where, f"must be true or false, got {_brief(value)}")
    return value


def _finite(value) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond float range
        return False


def _number(value, where: str, *, positive=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite(value):
        _fail(where, f"must be a finite number, got {_short(value) if isinstance(value, int) else _brief(value)}")
    if positive and value <= 0:
        _fail(where, f"must be positive, got {value!r}")
    return float(value)


def _matrix4(value, where: str) -> np.ndarray:
    try:
        M = _float_array(value)
    except (TypeError, ValueError) as exc:
        _fail(where, f"must be a 4x4 matrix of numbers ({exc})")
    if M.shape != (4, 4) or not np.isfinite(M).all():
        _fail(where, f"must be a finite 4x4 matrix, got shape {M.shape}")
    if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
        _fail(where, "last row must be [0, 0, 0, 1]")
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        _fail(where, "rotation part is not a proper rotation matrix (orthonormal, det +1)")
    return M


def read_image(path: Path):
    """Read a single-channel radiograph.

    Returns ``(image (H, W) float32, spacing [s_row, s_col] or None)``; the spacing comes
    from a DICOM header (PixelSpacing, else ImagerPixelSpacing).

    Raises CaseError naming the file when it is missing, unreadable or not single-channel.
    """
    if not path.is_file():
        raise CaseError(f"{path.name}: radiograph not found")
    spacing = None
    suffix = path.suffix.lower()
    try:
        if suffix in (".dcm", ".dicom") or _looks_like_dicom(path):
            import pydicom

            ds = pydicom.dcmread(str(path))
            img = ds.pixel_array
            sp = ds.get("PixelSpacing") or ds.get("ImagerPixelSpacing")
            if sp is not None:
                spacing = (float(sp[0]), float(sp[1]))
            if str(ds.get("PhotometricInterpretation", "")).upper() == "MONOCHROME1":
                img = img.max() - img  # bone brighter, as the contract says
        else:
            import cv2

            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None and suffix in (".tif", ".tiff"):
                import tifffile  # layouts OpenCV does not read (e.g. multi-page, odd dtypes)

                img = tifffile.imread(str(path))
            if img is None:
                raise ValueError("not a readable image")
    except CaseError:
        raise
    except Exception as exc:
        reraise_if_stopping(exc)
        raise CaseError(f"{path.name}: cannot read the radiograph ({exc})") from None
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] in (3, 4) and np.ptp(img[..., :3].astype(float), axis=2).max() == 0:
        img = img[..., 0]  # grey stored as RGB
    if img.ndim != 2:
        raise CaseError(f"{path.name}: radiograph must be single-channel, got shape {img.shape}")
    if min(img.shape) < 2:
        raise CaseError(f"{path.name}: radiograph is {img.shape[1]}x{img.shape[0]} pixels")
    img = img.astype(np.float32)
    if not np.isfinite(img).all():
        raise CaseError(f"{path.name}: radiograph has non-finite pixels")
    return img, spacing


def _looks_like_dicom(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
        return len(head) == 132 and head[128:132] == b"DICM"
    except OSError:
        return False


def _model_files(models_dir: Path, level: str) -> list[Path]:
    """The model files of ``level`` in ``models_dir`` (any case of the extension)."""
    return [p for p in sorted(models_dir.glob(f"{level}.*")) if p.suffix.lower() in MODEL_EXTENSIONS]


# ---------------------------------------------------------------- reading

def read_case(root, *, compute_frame=body_frame) -> Case:
    """Read and check a case directory.

    Parameters
    ----------
    root : path-like
        The case directory (holding case.toml).
    compute_frame : callable
        ``(vertices, faces) -> 4x4`` for levels without a frame in frames.json.

    Raises
    ------
    CaseError
        For problems with the case as a whole.
    """
    root = Path(root)
    toml_path = root / "case.toml"
    if not root.is_dir():
        raise CaseError(f"{root}: not a directory")
    if not toml_path.is_file():
        raise CaseError(f"{root}: no case.toml")
    try:
        cfg = tomllib.loads(toml_path.read_text())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CaseError(f"case.toml: not valid TOML ({exc})") from None

    name = cfg.get("name", root.name)
    if not isinstance(name, str) or not name.strip():
        _fail("case.toml: name", f"must be a non-empty string, got {name!r}")
    modality = cfg.get("modality")
    if modality not in ("eos", "conventional"):
        _fail("case.toml: modality", f"must be \"eos\" or \"conventional\", got {modality!r}")

    imgcfg = cfg.get("images")
    if imgcfg is None:
        _fail("case.toml: [images]", "section missing")
    if not isinstance(imgcfg, dict):
        _fail("case.toml: [images]", f"must be a table (frontal, lateral, pixel_spacing_mm), got {_brief(imgcfg)}")
    images, files, header_spacing = {}, {}, None
    for view in VIEWS:
        fname = imgcfg.get(view)
        if fname is None:
            _fail(f"case.toml: images.{view}", "missing (file name of the radiograph)")
        if not isinstance(fname, str) or not fname:
            _fail(f"case.toml: images.{view}", f"must be the file name of the radiograph, got {_brief(fname)}")
        files[view] = root / fname
        images[view], sp = read_image(files[view])
        header_spacing = header_spacing or sp
    spacing = imgcfg.get("pixel_spacing_mm", header_spacing)
    if spacing is None:
        _fail("case.toml: images.pixel_spacing_mm",
              "missing, and the radiographs carry no DICOM PixelSpacing or ImagerPixelSpacing")
    if not isinstance(spacing, (list, tuple)) or len(spacing) != 2:
        _fail("case.toml: images.pixel_spacing_mm", f"must be [row, column] in mm, got {spacing!r}")
    spacing = tuple(_number(s, "case.toml: images.pixel_spacing_mm", positive=True) for s in spacing)

    case = Case(root=root, name=name.strip(), modality=modality, spacing_mm=spacing,
                images=images, image_files=files)

    if modality == "eos":
        _read_eos(cfg, case)
    else:
        _read_conventional(cfg, case)

    ref = cfg.get("reference", {})
    if not isinstance(ref, dict):
        _fail("case.toml: [reference]", "must be a table")
    for region, default in DEFAULT_REFERENCES.items():
        lv = ref.get(region, default)
        if lv not in REGIONS[region]:
            _fail(f"case.toml: reference.{region}", f"{lv!r} is not a {region} level")
        case.references[region] = lv

    mcfg = cfg.get("models", {})
    if not isinstance(mcfg, dict):
        _fail("case.toml: [models]", "must be a table")
    space = mcfg.get("space", "RAS")
    if space not in ("RAS", "LPS"):
        _fail("case.toml: models.space", f"must be \"RAS\" or \"LPS\", got {space!r}")
    if not isinstance(mcfg.get("dir", "models"), str):
        _fail("case.toml: models.dir", f"must be a directory name, got {mcfg['dir']!r}")
    models_dir = root / mcfg.get("dir", "models")
    same_ct = mcfg.get("same_ct", True)
    if not isinstance(same_ct, bool):
        _fail("case.toml: models.same_ct", f"must be true or false, got {same_ct!r}")
    case.same_ct = same_ct

    points = _load_json(root / "points.json", "points.json")
    if not isinstance(points, dict):
        _fail("points.json", "must be an object keyed by level name")
    frames, frames_name, frames_path = {}, "frames.json", root / "frames.json"
    if not frames_path.exists() and (models_dir / "frames.json").is_file():
        # as `spinereport models` writes it, beside the models
        frames_path = models_dir / "frames.json"
        frames_name = f"{mcfg.get('dir', 'models')}/frames.json"
    if frames_path.exists():
        frames = _load_json(frames_path, frames_name)
        if not isinstance(frames, dict):
            _fail(frames_name, "must be an object keyed by level name")
    frames = dict(frames)
    anatomical_raw = frames.pop("anatomical", {})
    if not isinstance(anatomical_raw, dict):
        _fail(f"{frames_name}: anatomical", "must be an object keyed by level name")
    for lv in anatomical_raw:
        if lv not in LEVELS:
            _fail(f"{frames_name}: anatomical", f"{lv!r} is not a level name (C1..C7, T1..T12, L1..L5)")
    built, case.models_ct_spacing_mm = _read_models_json(models_dir)

    present = set()
    for lv in list(points) + list(frames):
        if lv not in LEVELS:
            src = "points.json" if lv in points else frames_name
            _fail(src, f"{lv!r} is not a level name (C1..C7, T1..T12, L1..L5)")
    if models_dir.is_dir():
        for p in models_dir.iterdir():
            if p.suffix.lower() in MODEL_EXTENSIONS and p.stem in LEVELS:
                present.add(p.stem)
    elif not models_dir.exists():
        case.warnings.append(f"models directory {models_dir.name}/ not found")
    present |= set(points)

    val = cfg.get("validation", {})
    if not isinstance(val, dict):
        _fail("case.toml: [validation]", "must be a table")
    truth_raw = {}
    if val.get("truth"):
        if not isinstance(val["truth"], str):
            _fail("case.toml: validation.truth", f"must be a file name, got {val['truth']!r}")
        truth_raw = _load_json(root / val["truth"], "case.toml: validation.truth")
        if not isinstance(truth_raw, dict):
            _fail(str(val["truth"]), "must be an object keyed by level name")
    case.ct_is_truth = _bool(val.get("ct_is_truth", False), "case.toml: validation.ct_is_truth")

    if not present:
        _fail("points.json", f"the case has no levels: no entries in points.json and no models in "
                             f"{mcfg.get('dir', 'models')}/")
    for lv in sort_levels(present):
        _read_level(case, lv, models_dir, space, points.get(lv), frames.get(lv), compute_frame)
    for lv in sort_levels(anatomical_raw):
        M = _matrix4(anatomical_raw[lv], f"{frames_name}: anatomical.{lv}")
        if lv in case.models:
            case.anatomical[lv] = LPS_TO_RAS @ M if space == "LPS" else M
    for lv, entry in built.items():
        if lv not in present:
            continue
        for w in entry["warnings"]:
            case.warnings.append(f"{lv}: {w} ({models_dir.name}/models.json)")
        if entry["status"] == "failed" and lv not in case.models:
            case.level_problems[lv] = (f"{models_dir.name}/models.json: its model could not be made: "
                                       f"{entry['reason']}")
    case.centre_only -= set(case.level_problems)
    _read_ct(cfg, case, space)

    for lv, M in truth_raw.items():
        if lv not in LEVELS:
            _fail(str(val["truth"]), f"{lv!r} is not a level name")
        T = _matrix4(M, f"{val['truth']}: {lv}")
        if lv not in present or not (models_dir.is_dir() and _model_files(models_dir, lv)):
            case.level_problems.setdefault(
                lv, f"{val['truth']} gives a pose for {lv}, but there is no model {mcfg.get('dir', 'models')}/{lv}.stl|.ply|.obj")
            continue
        if lv not in frames and lv not in case.level_problems:
            case.warnings.append(f"{lv}: truth given but no frame in frames.json; its errors use the computed frame")
        case.truth[lv] = T
    return case


def _read_ct(cfg, case: Case, space: str):
    """``[ct]``: the CT the models were made from and its vertebra labels (optional),
    cropped per level into ``case.ct``. A level without a label, or whose model does not
    lie on its label, gets a warning (its DRR is then made from its mesh); when no model
    lies on its label the CT and the models are not in one space: a CaseError."""
    c = cfg.get("ct")
    if c is None:
        return
    if not isinstance(c, dict):
        _fail("case.toml: [ct]", f"must be a table (volume, labels), got {_brief(c)}")
    unknown = set(c) - {"volume", "labels"}
    if unknown:
        _fail(f"case.toml: ct.{sorted(unknown)[0]}", "unknown key (ct takes volume and labels)")
    paths = {}
    for key, what in (("volume", "a NIfTI file or a DICOM series directory"),
                      ("labels", "a TotalSegmentator multilabel NIfTI or a directory of per-level masks")):
        if key not in c:
            _fail(f"case.toml: ct.{key}", f"missing ({what})")
        if not isinstance(c[key], str) or not c[key]:
            _fail(f"case.toml: ct.{key}", f"must be the path of {what}, got {_brief(c[key])}")
        p = case.root / c[key]
        if not p.exists():
            _fail(f"case.toml: ct.{key}", f"not found: {c[key]}")
        paths[key] = p
    from .ctinput import model_overlap, read_ct_levels

    wanted = [lv for lv in case.models]
    if not wanted:
        return
    try:
        levels = read_ct_levels(paths["volume"], paths["labels"], levels=wanted)
    except ValueError as exc:
        _fail("case.toml: [ct]", str(exc))
    except Exception as exc:
        reraise_if_stopping(exc)
        _fail("case.toml: [ct]", f"cannot read the CT ({type(exc).__name__}: {exc})")
    flip = np.diag([-1.0, -1.0, 1.0])
    on, flipped, off = [], [], []
    for lv, ct in levels.items():
        m = case.models[lv]
        V = m.vertices @ m.frame_ct[:3, :3].T + m.frame_ct[:3, 3]          # model space, RAS
        if model_overlap(ct, V) >= 0.8:
            on.append(lv)
        else:
            (flipped if model_overlap(ct, V @ flip) >= 0.8 else off).append(lv)
    if not on:
        hint = (f"; they would be if models.space were \"{'RAS' if space == 'LPS' else 'LPS'}\""
                if flipped else "")
        _fail("case.toml: [ct]", f"no model lies on its label in {paths['volume'].name}: the CT and the models "
                                 f"are not in one space{hint}")
    for lv in flipped + off:
        case.warnings.append(f"{lv}: its model does not lie on its label in {paths['labels'].name}; "
                             f"its DRR is made from the model")
    missing = [lv for lv in wanted if lv not in levels]
    if missing:
        case.warnings.append(f"no label in {paths['labels'].name} for {', '.join(missing)}; "
                             f"their DRRs are made from their models")
    case.ct = {lv: levels[lv] for lv in on}
    case.ct_files = {k: str(c[k]) for k in paths}
def _read_models_json(models_dir: Path) -> tuple[dict, tuple | None]:
    """Per-level status, reason and warnings from the ``models.json`` that ``spinereport
    models`` writes beside the models, and the voxel size (mm) of the CT they were made
    from; ({}, None) when there is none. A models.json that is not one is ignored (it is
    not part of the case format), and so is a voxel size that is not three positive
    numbers."""
    path = models_dir / "models.json"
    if not path.is_file():
        return {}, None
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return {}, None
    if not isinstance(doc, dict) or doc.get("format") != "spinereport-models/1" or not isinstance(
            doc.get("levels"), dict):
        return {}, None
    grid = doc.get("ct_grid")
    spacing = grid.get("spacing_mm") if isinstance(grid, dict) else None
    if not (isinstance(spacing, list) and len(spacing) == 3 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in spacing)):
        spacing = None
    out = {}
    for lv, e in doc["levels"].items():
        if lv not in LEVELS or not isinstance(e, dict):
            continue
        warnings = [str(w) for w in e.get("warnings", []) if isinstance(w, str)] \
            if isinstance(e.get("warnings"), list) else []
        out[lv] = {"status": e.get("status"), "reason": str(e.get("reason", "")), "warnings": warnings}
    return out, (tuple(float(x) for x in spacing) if spacing else None)


def _read_eos(cfg, case: Case):
    e = cfg.get("eos")
    if e is None:
        _fail("case.toml: [eos]", "section required when modality = \"eos\"")
    if not isinstance(e, dict):
        _fail("case.toml: [eos]", f"must be a table, got {_brief(e)}")
    out = {}
    for key in ("source_to_detector_mm", "source_to_isocenter_mm"):
        if key not in e:
            _fail(f"case.toml: eos.{key}", "missing")
        out[key] = _number(e[key], f"case.toml: eos.{key}", positive=True)
    if out["source_to_isocenter_mm"] >= out["source_to_detector_mm"]:
        _fail("case.toml: eos.source_to_isocenter_mm", "must be less than source_to_detector_mm")
    hf, hl = case.images["frontal"].shape[0], case.images["lateral"].shape[0]
    if hf != hl:
        _fail(f"{case.image_files['lateral'].name}",
              f"EOS views must have the same number of rows: frontal has {hf}, lateral {hl}")
    for view in VIEWS:
        key = f"{view}_center_column"
        default = (case.images[view].shape[1] - 1) / 2
        out[key] = _number(e.get(key, default), f"case.toml: eos.{key}")
    case.eos = out


def _read_conventional(cfg, case: Case):
    c = cfg.get("conventional")
    if c is None:
        _fail("case.toml: [conventional]", "section required when modality = \"conventional\"")
    if not isinstance(c, dict):
        _fail("case.toml: [conventional]", f"must be a table, got {_brief(c)}")
    fname = c.get("calibration")
    if fname is None:
        _fail("case.toml: conventional.calibration", "missing (file name of calibration.json)")
    if not isinstance(fname, str) or not fname:
        _fail("case.toml: conventional.calibration", f"must be the file name of calibration.json, got {_brief(fname)}")
    cal = _load_json(case.root / fname, "case.toml: conventional.calibration")
    if not isinstance(cal, dict) or not isinstance(cal.get("markers"), dict) or not cal["markers"]:
        _fail(f"{fname}: markers", "required: the world coordinates of every steel ball")
    for mid, xyz in cal["markers"].items():
        try:
            arr = _float_array(xyz)
        except (TypeError, ValueError):
            _fail(f"{fname}: markers.{mid}", f"must be [x, y, z], got {xyz!r}")
        if arr.shape != (3,) or not np.isfinite(arr).all():
            _fail(f"{fname}: markers.{mid}", f"must be finite [x, y, z], got {xyz!r}")
        case.markers[str(mid)] = arr
    for view in VIEWS:
        det = cal.get(view) or {}
        if not isinstance(det, dict):
            _fail(f"{fname}: {view}", "must map marker ids to [column, row]")
        out = {}
        for mid, cr in det.items():
            if mid not in case.markers:
                _fail(f"{fname}: {view}.{mid}", "detection of a marker not listed in markers")
            try:
                arr = _float_array(cr)
            except (TypeError, ValueError):
                _fail(f"{fname}: {view}.{mid}", f"must be [column, row], got {cr!r}")
            if arr.shape != (2,) or not np.isfinite(arr).all():
                _fail(f"{fname}: {view}.{mid}", f"must be finite [column, row], got {cr!r}")
            out[str(mid)] = arr
        case.detections[view] = out
    for key in ("source_to_detector_mm", "table_axis_to_detector_mm"):
        if key in c:
            case.calibration_hints[key] = _number(c[key], f"case.toml: conventional.{key}", positive=True)


def _read_picks(case: Case, lv: str, entry) -> tuple[dict, str | None, bool]:
    """Picks of both views for a level, the reason they cannot be used (or None), and
    whether the level is centre-only (both centres, too few contour points in a view)."""
    if entry is None:
        return {}, f"no entry for {lv} in points.json", False
    if not isinstance(entry, dict):
        return {}, f"points.json: {lv} must be an object with 'frontal' and 'lateral'", False
    out, problem, few = {}, None, None
    for view in VIEWS:
        v = entry.get(view)
        if v is None:
            problem = problem or f"points.json: {lv}.{view} is missing"
            continue
        if not isinstance(v, dict):
            problem = problem or (f"points.json: {lv}.{view} must be an object with 'center' and 'contour', "
                                  f"got {_brief(v)}")
            continue
        H, W = case.images[view].shape
        part = "center"
        try:
            center = _float_array(v.get("center", [np.nan, np.nan]))
            part = "contour"
            raw = v.get("contour", [])
            if not isinstance(raw, list):
                raise ValueError(f"must be a list of [column, row] pairs, got {_brief(raw)}")
            contour = _float_array(raw) if raw else np.zeros((0, 2))
            if contour.ndim != 2 or contour.shape[1] != 2:
                raise ValueError(f"must be [column, row] pairs, got an array of shape {contour.shape}")
        except (TypeError, ValueError) as exc:
            problem = problem or f"points.json: {lv}.{view}.{part}: {exc}"
            continue
        if center.shape != (2,):
            problem = problem or f"points.json: {lv}.{view}.center must be [column, row]"
            continue
        out[view] = Picks(center, contour)
        if "center" not in v:
            problem = problem or f"{view} body centre is missing (points.json: {lv}.{view}.center)"
        elif not np.isfinite(center).all():
            problem = problem or f"{view} body centre is not a finite number (points.json: {lv}.{view}.center)"
        elif not (-0.5 <= center[0] <= W - 0.5 and -0.5 <= center[1] <= H - 0.5):
            problem = problem or (f"{view} body centre {center.round(1).tolist()} lies outside the "
                                  f"{W}x{H} image (points.json: {lv}.{view}.center)")
        bad = ~np.isfinite(contour).all(axis=1)
        if bad.any():
            problem = problem or f"{view} contour has {int(bad.sum())} non-finite point(s) (points.json: {lv}.{view}.contour)"
            continue
        outside = ~((contour[:, 0] >= -0.5) & (contour[:, 0] <= W - 0.5)
                    & (contour[:, 1] >= -0.5) & (contour[:, 1] <= H - 0.5))
        if outside.any():
            problem = problem or (f"{view} contour has {int(outside.sum())} point(s) outside the {W}x{H} image "
                                  f"(points.json: {lv}.{view}.contour)")
        if len(contour) < MIN_CONTOUR_POINTS:
            few = few or (f"{view} contour has {len(contour)} points; need at least {MIN_CONTOUR_POINTS} "
                          f"(points.json: {lv}.{view}.contour)")
    if few and problem:
        # a level with too few contour points is fitted from its centres: say what it lacks
        problem = f"{problem}; a level with fewer than {MIN_CONTOUR_POINTS} contour points per view is " \
                  f"fitted from its body centres and the images, and needs both centres ({few})"
    return out, problem, bool(few) and problem is None


def _read_level(case: Case, lv, models_dir: Path, space, entry, frame_raw, compute_frame):
    picks, problem, centre_only = _read_picks(case, lv, entry)
    if picks:
        case.points[lv] = picks
    if centre_only:
        case.centre_only.add(lv)
    hits = _model_files(models_dir, lv) if models_dir.is_dir() else []
    if not hits:
        case.level_problems[lv] = (f"no model: expected {models_dir.name}/{lv}.stl, .ply or .obj")
        return
    if len(hits) > 1:
        names = " and ".join(f"{models_dir.name}/{p.name}" for p in hits)
        case.level_problems[lv] = f"two model files for {lv}: {names}; keep one"
        return
    mpath = hits[0]
    try:
        V, F, edges = load_mesh_with_edges(mpath)
    except MeshError as exc:
        case.level_problems[lv] = f"model {models_dir.name}/{mpath.name}: {exc}"
        return
    scale = scale_problem(V)
    if scale:
        case.level_problems[lv] = f"model {models_dir.name}/{mpath.name}: {scale}"
        return
    if space == "LPS":
        V = V * np.array([-1.0, -1.0, 1.0])
    if frame_raw is not None:
        try:
            Fm = _matrix4(frame_raw, f"frames.json: {lv}")
        except CaseError as exc:
            case.level_problems[lv] = str(exc)
            return
        if space == "LPS":
            # local -> LPS model; the local axes themselves stay RAS-directed.
            Fm = LPS_TO_RAS @ Fm
        case.frames_given.add(lv)
    else:
        Fm = compute_frame(V, F)
    inv = np.linalg.inv(Fm)
    local = V @ inv[:3, :3].T + inv[:3, 3]
    case.models[lv] = VertebraModel(lv, local, F, Fm)
    if edges is not None:
        case.models[lv].__dict__["edges"] = edges      # what its ``edges`` would compute again
    if problem:
        case.level_problems[lv] = problem
        case.centre_only.discard(lv)
