"""Which image pairs of a folder to match (``oetr pairs``; hloc's ``pairs_from_*`` steps).

:mod:`.retrieval` (global descriptors: VLAD of the lite network's XFeat cells), :mod:`.overlap` (candidates
ranked by the network's predicted overlap), :mod:`.covisibility` (the images sharing most 3D points in an
existing COLMAP model). The pairs file they become is :mod:`oetr.hloc.pair_lists`; the command is
:mod:`oetr.cli.pairs`.

May import: :mod:`oetr.geometry`, :mod:`oetr.data`, :mod:`oetr.model`, :mod:`oetr.utils`.
"""
