"""Data that ships inside the package (and so inside the wheel).

* ``demo.toml``: the recipes of the demo cases (:func:`spinereport.sim.simulate.ensure_demo_cases`).
* ``lumbar-mean-shape/``: the real mean L2-L5 surfaces of Clouthier et al. (MIT licence,
  attribution in its README), read by :func:`spinereport.sim.anatomy.mean_lumbar_vertebrae`.

Read them through :func:`files`, never through the repository's layout: an installed
wheel has no repository around it.
"""
from __future__ import annotations

from importlib import resources

__all__ = ["files", "DEMO_RECIPE", "MEAN_LUMBAR_SHAPE"]

#: File name of the demo recipes.
DEMO_RECIPE = "demo.toml"
#: Folder of the mean lumbar shapes.
MEAN_LUMBAR_SHAPE = "lumbar-mean-shape"


def files():
    """The package data's root, an :class:`importlib.resources.abc.Traversable`
    (``files() / DEMO_RECIPE``, ``files() / MEAN_LUMBAR_SHAPE / "LICENSE"``)."""
    return resources.files(__name__)
