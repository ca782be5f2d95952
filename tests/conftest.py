import os
import sys
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pytest  # noqa: E402

from simcases import simulated_case  # noqa: E402


@pytest.fixture(scope="session")
def lumbar_eos_dir(tmp_path_factory):
    """A simulated EOS case of the real mean lumbar shapes (L2-L5): its directory."""
    return simulated_case(tmp_path_factory, "lumbar-eos")


@pytest.fixture(scope="session")
def lumbar_conv_dir(tmp_path_factory):
    """A simulated rotating-table case of the real mean lumbar shapes (L2-L5): its directory."""
    return simulated_case(tmp_path_factory, "lumbar-conv")


@pytest.fixture(scope="session")
def lumbar_eos_ct_dir(tmp_path_factory):
    """A simulated EOS case (L3-L5) with its CT and labels in ct/ (not named in case.toml)."""
    return simulated_case(tmp_path_factory, "lumbar-eos-ct")


@pytest.fixture(scope="session")
def lumbar_eos_case(lumbar_eos_dir):
    """The simulated EOS lumbar case, read once: (Case, Acquisition)."""
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case

    case = read_case(lumbar_eos_dir)
    return case, build_cameras(case)


@pytest.fixture(scope="session")
def lumbar_conv_case(lumbar_conv_dir):
    """The simulated rotating-table lumbar case, read once: (Case, Acquisition)."""
    from spinereport.calibration import build_cameras
    from spinereport.case import read_case

    case = read_case(lumbar_conv_dir)
    return case, build_cameras(case)
