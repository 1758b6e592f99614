"""Synthetic scenes rendered on the CPU with open3d's RaycastingScene.

``world`` describes textured primitives, ``textures`` makes their textures, ``cameras`` places
cameras, ``render`` casts rays. ``datagen.sources.synthetic`` writes whole datasets in the
MegaDepth layout so that every later stage reads them like real data.

May import: the top-level modules of ``datagen`` (``errors``, ``io``); :mod:`oetr.geometry`.
"""
