"""datagen: SfM scenes -> image pairs with ground-truth overlap boxes -> webdataset shards.

Conventions used throughout the package (and stated again where they matter):

* Pixel coordinates follow COLMAP: ``(0, 0)`` is the top-left *corner* of the top-left pixel, so the
  centre of pixel ``(col u, row v)`` is at ``(u + 0.5, v + 0.5)``.
* Poses are ``cam_from_world`` 4x4 matrices (world-to-camera): ``x_cam = R @ x_world + t``.
  Cameras look down +z, with x to the right and y down.
* Depth maps are z-depth (distance along the optical axis), float32, ``0`` meaning invalid.
* Images are handed around as RGB ``uint8`` arrays of shape ``(H, W, 3)``.

Layout: the top-level modules are the vocabulary the folders share (``errors``, ``io``, ``megadepth_layout``,
``scene``, ``colmap_model``, ``point_depth``, ``cache``, ``timing``, ``config``); the folders, lowest first:
:mod:`datagen.workers` (processes that die with their parent), :mod:`datagen.synth` (the renderer),
:mod:`datagen.sources` (one module per input layout, and their registry), :mod:`datagen.training_pairs` (candidates,
ground truth, selection, sampling, splits), :mod:`datagen.build` (a build into shards), :mod:`datagen.report`
(previews, pictures, statistics), :mod:`datagen.photos` (photo collections reconstructed), :mod:`datagen.cli`
(the command). A folder imports only folders before it; ``datagen`` imports ``oetr`` (geometry, the shard format,
drawing) and never ``training``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("oetr")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
