"""oetr: overlap estimation to guide local feature matching (the network, inference, guided
matching and evaluation metrics).

Importing ``oetr`` is cheap; heavy parts (torch models, matchers) load when first used.

Folders by job, lowest first; a folder imports only folders before it (``tests/test_import_graph.py``
checks this, and that there is no import cycle):

* :mod:`oetr.utils`: the torch device, weights inside wheels, drawing;
* :mod:`oetr.geometry`: cameras, poses, pinhole and two-view maths, pose estimators, boxes, visibility;
* :mod:`oetr.data`: pair records and their checks, shard and image reading, object stores;
* :mod:`oetr.model`: the network, its inputs, checkpoints and loss;
* :mod:`oetr.matchers`: SIFT, ORB, DISK, LightGlue behind one protocol;
* :mod:`oetr.guidance`: guided matching, the first-pass boxes, the overlap modes, the guidance check;
* :mod:`oetr.pair_selection`: which image pairs to match (retrieval, predicted overlap, covisibility);
* :mod:`oetr.hloc`: hloc's files and the match step; :mod:`oetr.sfm`: reconstruction with pycolmap;
* :mod:`oetr.eval`: evaluation pairs and their files, the runner, metrics, cache, reports;
* :mod:`oetr.cli`: the ``oetr`` subcommands.

``oetr`` imports neither ``datagen`` nor ``training``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("oetr")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"
