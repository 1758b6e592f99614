"""pycolmap, imported the one safe way: after cv2. The two wheels bundle clashing zlib builds, and with pycolmap
loaded first ``cv2.imwrite`` of a PNG file aborts the process. Every module of the toolkit that uses pycolmap
imports it from here (``from oetr.utils.colmap import pycolmap``, inside the functions that need it: importing
pycolmap takes a while and installs glog's signal handlers)."""

from __future__ import annotations

import cv2  # noqa: F401  (first: see above)
import pycolmap

__all__ = ["pycolmap"]
