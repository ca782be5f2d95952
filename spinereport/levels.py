"""Level names and the regions of the paper (``CASE_FORMAT.md``, "Relative poses")."""
from __future__ import annotations

__all__ = ["LEVELS", "REGIONS", "DEFAULT_REFERENCES", "level_index", "sort_levels",
           "region_of", "region_members", "parse_levels"]

LEVELS: tuple[str, ...] = tuple(
    [f"C{i}" for i in range(1, 8)] + [f"T{i}" for i in range(1, 13)] + [f"L{i}" for i in range(1, 6)])

#: Levels that may belong to each region (C1 and C2 are fitted but in no region).
REGIONS: dict[str, tuple[str, ...]] = {
    "cervical": tuple(f"C{i}" for i in range(3, 8)),
    "thoracic": tuple(f"T{i}" for i in range(1, 13)),
    "lumbar": tuple(f"L{i}" for i in range(1, 6)),
}
DEFAULT_REFERENCES: dict[str, str] = {"cervical": "C7", "thoracic": "T12", "lumbar": "L5"}


def level_index(name: str) -> int:
    """Position of a level from the top (C1 = 0 ... L5 = 23); ValueError for a bad name."""
    try:
        return LEVELS.index(name)
    except ValueError:
        raise ValueError(f"{name!r} is not a level name (C1..C7, T1..T12, L1..L5)") from None


def sort_levels(names) -> list[str]:
    """Levels sorted cranial to caudal."""
    return sorted(names, key=level_index)


def region_of(level: str) -> str | None:
    """The region a level may belong to, or None (C1, C2)."""
    for region, members in REGIONS.items():
        if level in members:
            return region
    return None


def region_members(region: str, reference: str, present) -> list[str]:
    """The levels of ``present`` in ``region`` other than its ``reference``, cranial first."""
    return sort_levels([lv for lv in present if lv in REGIONS[region] and lv != reference])


def parse_levels(spec) -> list[str]:
    """``"C3-L5"``, ``"L2,L3"`` or a sequence of names -> level names, cranial first."""
    if isinstance(spec, str):
        names = []
        for part in spec.replace(" ", "").split(","):
            if not part:
                continue
            if "-" in part:
                a, b = part.split("-", 1)
                i, j = level_index(a), level_index(b)
                if i > j:
                    i, j = j, i
                names += list(LEVELS[i:j + 1])
            else:
                level_index(part)
                names.append(part)
    else:
        names = [str(n) for n in spec]
        for n in names:
            level_index(n)
    if not names:
        raise ValueError("no levels given")
    return sorted(set(names), key=level_index)
