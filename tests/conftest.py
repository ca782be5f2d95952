import os
import sys
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
sys.path.insert(0, str(Path(__file__).resolve().parent))

SHARED = Path(__file__).resolve().parents[1].parent / "shared"

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def lumbar_eos_case():
    """The shared EOS example (real mean lumbar anatomy), read once: (Case, Acquisition)."""
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case

    path = SHARED / "examples" / "lumbar-eos"
    assert path.is_dir(), f"the shared examples are expected at {path}"
    case = read_case(path)
    return case, build_cameras(case)


@pytest.fixture(scope="session")
def lumbar_conv_case():
    """The shared rotating-table example, read once: (Case, Acquisition)."""
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case

    path = SHARED / "examples" / "lumbar-conv"
    assert path.is_dir(), f"the shared examples are expected at {path}"
    case = read_case(path)
    return case, build_cameras(case)
