"""Marker rigs of the rotating-table system: steel balls in the panels users build.

A rig is a set of flat panels (acrylic plates holding steel balls on a grid) standing on
the table around the subject, turning with it (world = the table frame of
``CASE_FORMAT.md``). :func:`rig` builds one of :data:`RIGS`:

``oblique``
    The simulator's own three panels (:func:`spinereport.sim.simulate.marker_panels`):
    at 45°, 135° and 315° about the table axis, none edge-on in either view.
``facing-edge-on``
    One panel facing the frontal beam in front of the chest and two edge-on to it at the
    subject's sides (so facing the lateral beam, one behind the other in that view).
``corner``
    Two panels at right angles behind the subject and at its right side: one facing
    each beam.
``cage``
    Four panels around the subject, two facing each beam.

With a random generator each rig is built as one user would: the grid's pitch, rows and
columns, the panels' distances, heights and shifts, a few degrees of misalignment, and
the ball size vary (a seeded draw, so the same seed gives the same rig). Ball ids are
the panel's letter and a running number (``A01``...).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RIGS", "Panel", "Rig", "rig"]

RIGS = ("oblique", "facing-edge-on", "corner", "cage")


@dataclass(frozen=True)
class Panel:
    """One plate of balls. World (table frame) mm.

    ``centre`` is the grid's centre, ``across`` (unit, horizontal) the direction of its
    columns, ``normal`` (unit, horizontal) the plate's normal; ``cols`` × ``rows`` balls
    ``pitch_mm`` = (across, up) apart, the rows from the lowest; ``plate_mm`` the plate's
    (width, height, thickness).
    """

    name: str
    centre: tuple
    across: tuple
    normal: tuple
    cols: int
    rows: int
    pitch_mm: tuple
    plate_mm: tuple = (0.0, 0.0, 8.0)

    def balls(self) -> np.ndarray:
        """Ball centres ``(cols * rows, 3)``, row by row from the lowest."""
        c, a = np.asarray(self.centre, float), np.asarray(self.across, float)
        out = []
        for r in range(self.rows):
            for k in range(self.cols):
                u = (k - (self.cols - 1) / 2) * self.pitch_mm[0]
                z = (r - (self.rows - 1) / 2) * self.pitch_mm[1]
                out.append(c + u * a + [0.0, 0.0, z])
        return np.array(out)


@dataclass(frozen=True)
class Rig:
    """A marker rig: its panels and balls."""

    name: str
    panels: tuple
    ball_radius_mm: float = 1.5

    def markers(self) -> dict:
        """``{id: [x, y, z]}`` for calibration.json."""
        if self.name == "oblique":
            from .simulate import marker_panels

            return marker_panels()                      # the very coordinates of the clean world
        out = {}
        for p in self.panels:
            for k, x in enumerate(p.balls(), start=1):
                out[f"{p.name}{k:02d}"] = [float(v) for v in x]
        return out

    def plates(self):
        """Closed meshes ``(V, F)`` of the acrylic plates (for the radiograph)."""
        from .torso import box_mesh

        out = []
        for p in self.panels:
            w, h, t = p.plate_mm
            if w <= 0 or h <= 0:
                w = (p.cols - 1) * p.pitch_mm[0] + 40.0
                h = (p.rows - 1) * p.pitch_mm[1] + 40.0
            a, n = np.asarray(p.across, float), np.asarray(p.normal, float)
            R = np.c_[a, n, [0.0, 0.0, 1.0]]
            # the balls sit in the plate's front half
            out.append(box_mesh(np.asarray(p.centre, float) - 0.25 * t * n, (w / 2, t / 2, h / 2), R))
        return out


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _turn(v, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], 0.0)


def rig(name: str, *, rng=None, centre_height_mm: float = 1250.0) -> Rig:
    """A rig of :data:`RIGS`; with ``rng``, built as a user would (see the module docstring).

    Parameters
    ----------
    name : str
    rng : numpy.random.Generator, optional
        None: the nominal build.
    centre_height_mm : float
        Height of the panels' centres above the table (the detector's centre).
    """
    if name not in RIGS:
        raise ValueError(f"rig must be one of {RIGS}, got {name!r}")
    if name == "oblique":
        from .simulate import marker_panels

        m = marker_panels()
        # expressed as panels of 3 x 6 (the layout of marker_panels, exactly)
        panels = []
        for p in "ABC":
            X = np.array([v for k, v in m.items() if k[0] == p])
            panels.append(_as_panel(p, X))
        return Rig("oblique", tuple(panels), 1.5)
    g = rng if rng is not None else None

    def jit(sd):
        return float(g.normal(0.0, sd)) if g is not None else 0.0

    def pick(options, default):
        return options[int(g.integers(len(options)))] if g is not None else default

    pitch = (pick((30.0, 35.0, 40.0, 50.0), 40.0), pick((60.0, 75.0, 80.0, 100.0), 80.0))
    rows = pick((5, 6, 7, 8), 6)
    radius = pick((1.0, 1.5, 1.5, 2.0), 1.5)
    z0 = centre_height_mm + jit(40.0)
    specs = {
        # letter, direction of the normal (toward the subject is -normal), distance, cols
        "facing-edge-on": [("A", (0.0, 1.0), 215.0, 4), ("B", (1.0, 0.0), 225.0, 3), ("C", (-1.0, 0.0), 225.0, 3)],
        "corner": [("A", (0.0, -1.0), 210.0, 4), ("B", (1.0, 0.0), 220.0, 4)],
        "cage": [("A", (0.0, 1.0), 215.0, 3), ("B", (1.0, 0.0), 225.0, 3), ("C", (0.0, -1.0), 215.0, 3),
                 ("D", (-1.0, 0.0), 225.0, 3)],
    }[name]
    panels = []
    for k, (letter, nrm, dist, cols) in enumerate(specs):
        n = np.array(_turn((*nrm, 0.0), jit(2.0)))
        a = np.cross([0.0, 0.0, 1.0], n)
        dist = dist + jit(10.0)
        # shifted along itself and in height, differently per panel, so that no two
        # panels' balls line up in either view
        shift = (k - 1) * 0.3 * pitch[0] + jit(4.0)
        dz = k * 0.27 * pitch[1] + jit(5.0)
        c = dist * n + shift * a + [0.0, 0.0, z0 + dz]
        panels.append(Panel(letter, tuple(c), tuple(_unit(a)), tuple(_unit(n)), cols, rows, pitch))
    return Rig(name, tuple(panels), radius)


def _as_panel(letter, X):
    """The Panel of 3 x 6 balls ``X`` (rows from the lowest, as marker_panels lists them)."""
    rows, cols = 6, 3
    G = X.reshape(rows, cols, 3)
    centre = G.mean(axis=(0, 1))
    across = _unit(G[0, -1] - G[0, 0])
    normal = np.cross(across, [0.0, 0.0, 1.0])
    pitch = (float(np.linalg.norm(G[0, 1] - G[0, 0])), float(G[1, 0, 2] - G[0, 0, 2]))
    return Panel(letter, tuple(centre), tuple(across), tuple(_unit(normal)), cols, rows, pitch)
