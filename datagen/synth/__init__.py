"""Synthetic scenes rendered on the CPU with open3d's RaycastingScene, and the datasets ``datagen synth`` writes.

``world`` describes textured primitives, ``textures`` makes their textures (from ``photos``, or procedural),
``cameras`` places cameras, ``appearance`` changes how a view looks (night, thermal-like, low texture),
``render`` casts rays. ``generate`` writes whole datasets in the MegaDepth layout so that every later stage
reads them like real data (:mod:`datagen.sources.synthetic` reads them back).

May import: ``datagen`` (its version) and its top-level modules (``errors``, ``io``, ``colmap_model``),
:mod:`datagen.workers`; :mod:`oetr.geometry`. Not :mod:`datagen.sources`, which imports this folder.
"""
