"""The clinic world's beam and detector: attenuation, spectrum, scatter, noise, EOS traits."""
import numpy as np
import pytest

from spinereport.sim.detector import (EOS_DETECTOR, FLAT_PANEL, MATERIALS, Detector, expose, mu_per_mm,
                                      spectrum)


def test_bone_contrast_falls_with_energy():
    E = np.array([30.0, 60.0, 100.0])
    ratio = mu_per_mm("bone", E) / mu_per_mm("water", E)
    assert (np.diff(ratio) < 0).all() and ratio[0] > 5 and 1.5 < ratio[-1] < 2.5
    assert mu_per_mm("water", 60.0) == pytest.approx(0.0206, rel=0.01)
    with pytest.raises(ValueError, match="material"):
        mu_per_mm("gold", 60.0)
    with pytest.raises(ValueError, match="energies"):
        mu_per_mm("water", 5.0)


def test_spectrum_is_normalised_and_hardened_by_copper():
    E, w = spectrum(90.0, cu_mm=0.0)
    E2, w2 = spectrum(90.0, cu_mm=0.3)
    assert w.sum() == pytest.approx(1.0) and E.max() < 90.0
    assert (E2 * w2).sum() > (E * w).sum() + 2.0       # a harder beam: mean energy up
    with pytest.raises(ValueError, match="kvp"):
        spectrum(200.0)


def _phantom(shape=(200, 160)):
    """Water slab 200 mm (a body) with a 10 mm bone bar in the middle rows, air at the sides."""
    water = np.zeros(shape)
    water[:, 30:130] = 200.0
    bone = np.zeros(shape)
    bone[80:120, 70:90] = 10.0
    return {"water": water, "bone": bone}


def test_bone_is_brighter_and_air_saturates():
    from dataclasses import replace

    det = replace(EOS_DETECTOR["frontal"], compress=0.0, sharpen=0.0)     # the signal as detected
    ex = expose(_phantom(), (0.5, 0.5), det, rng=np.random.default_rng(0))
    img = ex.expected
    assert img[100, 80] > img[100, 50] + 500              # bone over soft tissue
    assert img[100, 50] > img[100, 5]                      # soft tissue over air
    assert np.ptp(img[20:180, 2:10]) < 1.0                 # air: saturated, flat
    assert ex.image.dtype == np.uint16 and ex.image.shape == (200, 160)


def test_scatter_to_primary_ratio_is_the_views():
    ph = _phantom()
    region = np.zeros((200, 160), bool)
    region[:, 60:100] = True
    base = Detector("flat-panel", 90.0, spr=0.0, compress=0.0, sharpen=0.0, glare_fraction=0.0)
    lo = expose(ph, (0.5, 0.5), base, rng=np.random.default_rng(1), spine_region=region).expected
    from dataclasses import replace

    hi = expose(ph, (0.5, 0.5), replace(base, spr=1.0), rng=np.random.default_rng(1), spine_region=region).expected
    # display value is -ln(signal) * scale: with SPR 1 the signal behind the body doubles
    scale = 65535.0 / 12.0
    assert np.median((lo - hi)[region]) / scale == pytest.approx(np.log(2.0), rel=0.05)
    assert FLAT_PANEL["lateral"].spr > FLAT_PANEL["frontal"].spr
    assert EOS_DETECTOR["lateral"].spr > EOS_DETECTOR["frontal"].spr


def test_noise_falls_with_the_quanta():
    ph = {"water": np.full((200, 200), 200.0)}
    from dataclasses import replace

    base = Detector("flat-panel", 90.0, spr=0.0, compress=0.0, sharpen=0.0, glare_fraction=0.0,
                    mtf_sigma_mm=(0.0, 0.0))
    sd = []
    for q in (1e3, 1e4):
        ex = expose(ph, (0.5, 0.5), replace(base, quanta_per_mm2=q), rng=np.random.default_rng(2))
        sd.append(np.std(ex.image[20:-20, 20:-20].astype(float) - ex.expected[20:-20, 20:-20]))
    assert sd[0] / sd[1] == pytest.approx(np.sqrt(10.0), rel=0.15)


def test_eos_rows_have_gains_of_their_own():
    ph = {"water": np.full((300, 200), 200.0)}
    from dataclasses import replace

    for det, striped in ((replace(EOS_DETECTOR["frontal"], quanta_per_mm2=1e7, compress=0.0, sharpen=0.0), True),
                         (replace(FLAT_PANEL["frontal"], quanta_per_mm2=1e7, compress=0.0, sharpen=0.0), False)):
        img = expose(ph, (0.5, 0.5), det, rng=np.random.default_rng(3)).image.astype(float)
        rows = img[20:-20, 20:-20].mean(axis=1)
        cols = img[20:-20, 20:-20].mean(axis=0)
        assert (np.std(rows) > 5 * np.std(cols)) == striped


def test_unknown_material_is_refused():
    with pytest.raises(ValueError, match="unknown materials"):
        expose({"lead": np.zeros((10, 10))}, (1.0, 1.0), FLAT_PANEL["frontal"], rng=np.random.default_rng(0))
    assert MATERIALS[:3] == ("water", "adipose", "bone")
