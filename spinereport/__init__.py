"""spinereport: 3D spinal alignment from standing biplanar radiographs and CT vertebral models.

The package reads as the pipeline it is, one module a stage:

``case`` (reading) → ``geometry`` / ``calibration`` (cameras, DLT, markers) → ``models``
(meshes, frames) → ``silhouette`` (outlines, D_mean; the hot path) → ``fitting``
(Nelder–Mead) → ``edges`` (image contours) → ``uncertainty`` (pose covariances) →
``alignment`` (relative poses, statistics) → ``clinical`` (Cobb, kyphosis, lordosis,
rotation, supine to standing) → ``results`` → ``render`` / ``figures`` / ``report`` →
``batch``.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("spinereport")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.2.3"
