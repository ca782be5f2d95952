"""Beam and detector of the clinic world: from per-material path lengths to a radiograph.

The simulator's ray casting (:mod:`.drr`) gives, per pixel, the path length through
each basis material (:data:`MATERIALS`: soft tissue as water, adipose tissue, cortical
bone, steel), in mm of the material at its nominal density. :func:`expose` turns them
into what a clinical system stores:

1. **Energy-dependent attenuation.** A tungsten-anode spectrum (Kramers' law,
   ``(kVp - E) / E`` photons per keV, through the tube's aluminium and copper
   filtration) is attenuated by each material's own ``mu(E)``: bone's contrast over
   soft tissue falls with the tube voltage and with the tissue in front of it (beam
   hardening). The detector weights the photons it absorbs by energy (a flat panel)
   or counts them (the EOS gas detector).
2. **Scatter**: a broad additive fluence, ``kappa * G(sigma) * (N0 - primary)`` (the
   photons that interacted, spread by a wide Gaussian), scaled so that the
   scatter-to-primary ratio behind the spine is the view's (:attr:`Detector.spr`; the
   lateral view's is larger; the EOS slot rejects most of it, a grid less).
3. **Quantum noise**: the fluence is fixed by an automatic exposure, so many quanta
   per mm² behind the spine (:attr:`Detector.quanta_per_mm2`); counts are Poisson
   (drawn as a Gaussian of the same variance), then blurred by the detector with the
   signal.
4. **The detector's MTF**: a Gaussian core and a broad low tail (glare) for a flat
   panel; for EOS, a Gaussian (wider vertically: the scan's own sampling) and the
   slot's aperture (a vertical box).
5. **EOS slot-scan traits**: a gain per row (each row is its own exposure of the
   moving line detector) and saturation where little tissue attenuates (at the skin
   line and outside the body).
6. **Log and display processing**: ``-ln`` of the signal relative to the open beam,
   then the dynamic-range compression and mild edge enhancement of clinical image
   processing, mapped to 16 bits, bone brighter.

Attenuation coefficients are mass attenuation coefficients (total, with coherent
scattering) rounded from NIST XCOM (Berger MJ, Hubbell JH, Seltzer SM, et al. XCOM:
Photon Cross Sections Database, NIST Standard Reference Database 8,
doi:10.18434/T48G6X) for water, ICRU-44 adipose tissue and cortical bone, iron,
aluminium and copper, at 10-150 keV, interpolated log-log. Detector absorption
efficiencies are smooth approximations for 0.6 mm CsI and a xenon gas chamber, not
measurements.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["MATERIALS", "DENSITY", "Detector", "EOS_DETECTOR", "FLAT_PANEL", "detector_for",
           "mu_per_mm", "spectrum", "expose", "Exposure"]

#: Basis materials of the path-length images, in this order.
MATERIALS = ("water", "adipose", "bone", "steel")
#: Nominal density of each, g/cm³ (path lengths are mm of the material at this density).
DENSITY = {"water": 1.0, "adipose": 0.95, "bone": 1.92, "steel": 7.87, "aluminium": 2.699,
           "copper": 8.96}

_E_KEV = np.array([10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 100.0, 150.0])
#: Mass attenuation coefficients, cm²/g.
_MU_RHO = {
    "water": [5.329, 1.673, 0.8096, 0.3756, 0.2683, 0.2269, 0.2059, 0.1837, 0.1707, 0.1505],
    "adipose": [3.268, 1.113, 0.5965, 0.3253, 0.2490, 0.2171, 0.2002, 0.1809, 0.1686, 0.1490],
    "bone": [28.51, 9.032, 4.001, 1.331, 0.6655, 0.4242, 0.3148, 0.2229, 0.1855, 0.1480],
    "steel": [170.6, 57.08, 25.68, 8.176, 3.629, 1.958, 1.205, 0.5952, 0.3717, 0.1964],
    "aluminium": [26.23, 7.955, 3.441, 1.128, 0.5685, 0.3681, 0.2778, 0.2018, 0.1704, 0.1378],
    "copper": [215.9, 74.05, 33.79, 10.92, 4.862, 2.613, 1.593, 0.7630, 0.4584, 0.2217],
}


def mu_per_mm(material: str, energy_kev) -> np.ndarray:
    """Linear attenuation (1/mm) of ``material`` at its nominal density."""
    if material not in _MU_RHO:
        raise ValueError(f"material must be one of {sorted(_MU_RHO)}, got {material!r}")
    E = np.asarray(energy_kev, dtype=np.float64)
    if (E < _E_KEV[0]).any() or (E > _E_KEV[-1]).any():
        raise ValueError(f"energies must lie within {_E_KEV[0]:g}-{_E_KEV[-1]:g} keV")
    mr = np.exp(np.interp(np.log(E), np.log(_E_KEV), np.log(_MU_RHO[material])))
    return mr * DENSITY[material] / 10.0


def spectrum(kvp: float, *, al_mm: float = 2.5, cu_mm: float = 0.1, step_kev: float = 7.5):
    """Energies (keV, bin centres) and relative photon numbers of a filtered tungsten
    spectrum (Kramers' law, each bin's mean over 1 keV steps), normalised to sum to 1."""
    if not 40.0 <= kvp <= 150.0:
        raise ValueError(f"kvp must be within 40-150, got {kvp}")
    fine = np.arange(15.5, kvp, 1.0)
    phi_f = (kvp - fine) / fine * np.exp(-mu_per_mm("aluminium", fine) * al_mm - mu_per_mm("copper", fine) * cu_mm)
    edges = np.arange(15.0, kvp + step_kev, step_kev)
    which = np.digitize(fine, edges) - 1
    n = int(which.max()) + 1
    w = np.bincount(which, weights=phi_f, minlength=n)
    E = np.bincount(which, weights=phi_f * fine, minlength=n) / np.maximum(w, 1e-30)
    keep = w > 0
    return E[keep], w[keep] / w[keep].sum()


@dataclass(frozen=True)
class Detector:
    """A view's beam and detector.

    Attributes
    ----------
    kind : {"eos", "flat-panel"}
        EOS: photon counting (each absorbed photon weighs 1), slot-scan traits; flat
        panel: energy integrating.
    kvp, al_mm, cu_mm : float
        Tube voltage and filtration.
    quanta_per_mm2 : float
        Absorbed quanta per mm² behind the spine (the automatic exposure's target),
        before the detector's blur.
    spr : float
        Scatter-to-primary ratio behind the spine.
    scatter_sigma_mm : float
        Width (SD) of the scatter's spread at the detector.
    mtf_sigma_mm : (float, float)
        Gaussian core of the MTF, (row, column) SD at the detector.
    glare_fraction, glare_sigma_mm : float
        Share and SD of the MTF's low broad tail.
    slot_mm : float
        EOS: height of the slot aperture (a vertical box); 0 for none.
    row_gain_sd : float
        EOS: SD of the per-row gain (relative).
    saturation : float
        The signal clips at this fraction of the open beam's (1 = never below it).
    compress, compress_sigma_mm : float
        Display: the share of the broad background (SD ``compress_sigma_mm``) taken
        off the log image (dynamic-range compression).
    sharpen, sharpen_sigma_mm : float
        Display: unsharp-mask gain and width.
    """

    kind: str
    kvp: float
    al_mm: float = 2.5
    cu_mm: float = 0.1
    quanta_per_mm2: float = 2.0e4
    spr: float = 0.3
    scatter_sigma_mm: float = 50.0
    mtf_sigma_mm: tuple = (0.15, 0.15)
    glare_fraction: float = 0.03
    glare_sigma_mm: float = 4.0
    slot_mm: float = 0.0
    row_gain_sd: float = 0.0
    saturation: float = 1.0
    compress: float = 0.5
    compress_sigma_mm: float = 20.0
    sharpen: float = 0.3
    sharpen_sigma_mm: float = 1.0

    def __post_init__(self):
        if self.kind not in ("eos", "flat-panel"):
            raise ValueError(f"kind must be 'eos' or 'flat-panel', got {self.kind!r}")
        if not (self.quanta_per_mm2 > 0 and self.spr >= 0 and 0 < self.saturation <= 1):
            raise ValueError("quanta_per_mm2 must be positive, spr >= 0 and saturation in (0, 1]")

    def efficiency(self, E) -> np.ndarray:
        """Absorbed fraction of the photons of energy ``E`` (keV) (approximate)."""
        E = np.asarray(E, float)
        if self.kind == "eos":     # xenon gas chamber: K edge at 34.6 keV
            return np.where(E < 34.6, 0.85, 0.95) * np.exp(-np.maximum(E - 34.6, 0) / 90.0)
        return np.where(E < 33.2, 0.98, 0.99) * np.exp(-np.maximum(E - 33.2, 0) / 70.0)   # CsI


#: The paper's sterEOS views (frontal, lateral): low dose, little scatter (slot), slot blur.
EOS_DETECTOR = {
    "frontal": Detector("eos", 85.0, cu_mm=0.1, quanta_per_mm2=6.0e3, spr=0.12, mtf_sigma_mm=(0.22, 0.18),
                        glare_fraction=0.01, slot_mm=0.5, row_gain_sd=0.006, saturation=0.55),
    "lateral": Detector("eos", 100.0, cu_mm=0.1, quanta_per_mm2=6.0e3, spr=0.25, mtf_sigma_mm=(0.22, 0.18),
                        glare_fraction=0.01, slot_mm=0.5, row_gain_sd=0.006, saturation=0.55),
}
#: A flat-panel (CsI) radiography room with an anti-scatter grid.
FLAT_PANEL = {
    "frontal": Detector("flat-panel", 90.0, quanta_per_mm2=2.5e4, spr=0.5, mtf_sigma_mm=(0.13, 0.13)),
    "lateral": Detector("flat-panel", 100.0, quanta_per_mm2=2.5e4, spr=1.0, mtf_sigma_mm=(0.13, 0.13)),
}


def detector_for(modality: str, view: str) -> Detector:
    """The clinic world's :class:`Detector` of a view."""
    table = EOS_DETECTOR if modality == "eos" else FLAT_PANEL
    return table[view]


@numba.njit(cache=True, parallel=True, fastmath=True)
def _polychromatic(L, mu, weights, out):
    """``out[p] = sum_k weights[k] exp(-sum_m mu[k, m] L[m, p])`` over the pixels ``p``."""
    nm, n = L.shape
    nk = mu.shape[0]
    for p in numba.prange(n):
        acc = 0.0
        for k in range(nk):
            e = 0.0
            for m in range(nm):
                e += mu[k, m] * L[m, p]
            acc += weights[k] * np.exp(-e)
        out[p] = acc


@dataclass(frozen=True)
class Exposure:
    """A radiograph as stored, and the same without noise.

    Attributes
    ----------
    image : (H, W) uint16
        Bone brighter, as written to the case.
    expected : (H, W) float32
        The display value (same scale as ``image``) without quantum noise or row gains.
    open_log : float
        The stored value of ``-ln`` of the open beam (air): where the image saturates.
    """

    image: np.ndarray
    expected: np.ndarray
    open_log: float


def _gauss(img, sig_rc):
    import cv2

    sr, sc = sig_rc
    if sr <= 0 and sc <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=max(sc, 1e-3), sigmaY=max(sr, 1e-3),
                            borderType=cv2.BORDER_REPLICATE)


def _broad(img, sigma_px, *, step: int):
    """A wide Gaussian blur, computed on a grid ``step`` times coarser."""
    import cv2

    H, W = img.shape
    small = cv2.resize(img, (max(1, W // step), max(1, H // step)), interpolation=cv2.INTER_AREA)
    small = _gauss(small, (sigma_px / step, sigma_px / step))
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)


def expose(paths: dict, spacing_mm, detector: Detector, *, rng, spine_region=None,
           full_scale: float = 12.0) -> Exposure:
    """A clinical radiograph from per-material path lengths.

    Parameters
    ----------
    paths : dict material -> (H, W) array
        Path length (mm at the material's nominal density) through each of
        :data:`MATERIALS` (missing ones are zero).
    spacing_mm : (float, float)
        ``[s_row, s_col]`` at the detector.
    detector : Detector
    rng : numpy.random.Generator
    spine_region : (H, W) bool array, optional
        Where the automatic exposure and the scatter-to-primary ratio are measured
        (default: the central fifth of the image's columns).
    full_scale : float
        The display value (a line integral) that maps to 65535.

    Returns
    -------
    Exposure
    """
    unknown = set(paths) - set(MATERIALS)
    if unknown:
        raise ValueError(f"unknown materials {sorted(unknown)}; expected {MATERIALS}")
    shape = next(iter(paths.values())).shape
    H, W = shape
    s_row, s_col = (float(x) for x in spacing_mm)
    E, phi = spectrum(detector.kvp, al_mm=detector.al_mm, cu_mm=detector.cu_mm)
    eta = detector.efficiency(E)
    w = phi * eta * (1.0 if detector.kind == "eos" else E / E.mean())
    w = w / w.sum()                                     # open beam: signal 1 per quantum weight
    mu = np.stack([mu_per_mm(m, E) for m in MATERIALS], axis=1)         # (k, m)
    used = [m for m in MATERIALS if m in paths]
    L = np.zeros((len(used), H * W), np.float32)
    for i, m in enumerate(used):
        L[i] = np.asarray(paths[m], np.float32).ravel()
    mu = mu[:, [MATERIALS.index(m) for m in used]].astype(np.float32)
    T = np.empty(H * W, np.float32)
    _polychromatic(L, mu, w.astype(np.float32), T)
    T = T.reshape(shape).astype(np.float32)            # primary transmission, open beam 1
    if spine_region is None:
        spine_region = np.zeros(shape, bool)
        spine_region[:, int(0.4 * W):int(0.6 * W)] = True
        spine_region &= T < 0.5                          # within the body
        if not spine_region.any():
            spine_region[:, int(0.4 * W):int(0.6 * W)] = True
    # scatter, scaled to the view's scatter-to-primary ratio behind the spine
    px = 0.5 * (s_row + s_col)
    spread = _broad(1.0 - T, detector.scatter_sigma_mm / px, step=max(1, int(4.0 / px)))
    ref_p = float(np.median(T[spine_region]))
    ref_s = float(np.median(spread[spine_region]))
    kappa = detector.spr * ref_p / ref_s if ref_s > 0 else 0.0
    fluence = T + kappa * spread
    # the automatic exposure: this many quanta per pixel behind the spine
    q_open = detector.quanta_per_mm2 * s_row * s_col / float(np.median(fluence[spine_region]))
    # MTF: core, glare, slot
    def mtf(img):
        core = _gauss(img, (detector.mtf_sigma_mm[0] / s_row, detector.mtf_sigma_mm[1] / s_col))
        if detector.glare_fraction > 0:
            core = (1 - detector.glare_fraction) * core + detector.glare_fraction * _broad(
                img, detector.glare_sigma_mm / px, step=max(1, int(1.0 / px)))
        if detector.slot_mm > 0:
            import cv2

            k = max(1, int(round(detector.slot_mm / s_row)))
            core = cv2.blur(core, (1, k), borderType=cv2.BORDER_REPLICATE)
        return core

    # quanta arrive at random, then spread with the detector's blur (signal and noise alike)
    counts = fluence * q_open
    noisy = counts + rng.standard_normal(shape).astype(np.float32) * np.sqrt(np.maximum(counts, 0.0))
    expected = mtf(fluence)
    signal = mtf(noisy) / q_open
    if detector.row_gain_sd > 0:
        gain = 1.0 + detector.row_gain_sd * rng.standard_normal(H).astype(np.float32)
        signal = signal * gain[:, None]
    sat = detector.saturation
    signal = np.minimum(np.maximum(signal, 1e-6), sat)
    expected = np.minimum(np.maximum(expected, 1e-6), sat)

    def display(sig):
        p = -np.log(sig)
        if detector.compress > 0:
            p = p - detector.compress * (_broad(p, detector.compress_sigma_mm / px, step=max(1, int(2.0 / px)))
                                         - float(np.median(p[spine_region])))
        if detector.sharpen > 0:
            p = p + detector.sharpen * (p - _gauss(p, (detector.sharpen_sigma_mm / s_row,
                                                       detector.sharpen_sigma_mm / s_col)))
        return p

    p_noisy, p_exp = display(signal), display(expected)
    scale = 65535.0 / full_scale
    # bone brighter; the open beam (saturated) at a small positive value
    offset = -float(np.log(sat)) - 0.02 * full_scale
    img = np.clip(np.rint((p_noisy - offset) * scale), 0, 65535).astype(np.uint16)
    exp_img = ((p_exp - offset) * scale).astype(np.float32)
    return Exposure(img, exp_img, float((-np.log(sat) - offset) * scale))
