"""Shared helpers of the benchmark scripts (printing in the paper's Table 1 layout)."""
from __future__ import annotations

import numpy as np

COMPONENTS = ("rx (deg)", "ry (deg)", "rz (deg)", "tx (mm)", "ty (mm)", "tz (mm)")


def stats(E: np.ndarray):
    """Mean, SD (n - 1) and RMSE per column of an (n, 6) error array."""
    E = np.asarray(E, float).reshape(-1, 6)
    sd = E.std(axis=0, ddof=1) if len(E) > 1 else np.full(6, np.nan)
    return E.mean(axis=0), sd, np.sqrt((E ** 2).mean(axis=0))


def table(rows, title=""):
    """Print rows of (region, label, stat name, (6,) values) as Table 1 does."""
    if title:
        print(title)
    print(f"{'region':<10}{'system':<12}{'':<6}" + "".join(f"{c:>10}" for c in COMPONENTS))
    for region, label, name, vals in rows:
        print(f"{region:<10}{label:<12}{name:<6}" + "".join(
            f"{v:>10.2f}" if np.isfinite(v) else f"{'-':>10}" for v in vals))
