"""Photo collections made into COLMAP workspaces by the toolkit's own SfM path, for ``datagen build``.

``datagen reconstruct`` (:func:`datagen.photos.run.run_reconstruct`): each collection (one folder a scene,
:mod:`.collections`) is paired, matched, mapped with pycolmap, gated on its quality and laid out as an
undistorted COLMAP workspace (:mod:`.scene`), resumably, with a per-scene report (:mod:`.report`); the settings are
one dataclass whose fields are the command's flags (:mod:`.config`).

May import: :mod:`datagen.errors`, :mod:`datagen.config`, :mod:`datagen.workers`, :mod:`datagen.build` (its lock
and Ray connection), and :mod:`oetr` (pairs, matching, reconstruction).
"""
