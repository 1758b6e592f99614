"""A scene's pairs and their ground truth: which pairs of a scene a build keeps.

:mod:`.covisibility` (the cheap candidate prefilter), :mod:`.overlap` (ground-truth overlap and boxes from
depth, or sparse points), :mod:`.selection` (candidates, scoring, range and box checks, balanced sampling),
:mod:`.sampling` (overlap bins, quotas, seeds), :mod:`.splits` (train/val/excluded scenes, IMC2021).

May import: the top-level modules of ``datagen`` (``errors``, ``io``, ``scene``, ``cache``, ``timing``,
``config``), :mod:`oetr.geometry`.
"""
