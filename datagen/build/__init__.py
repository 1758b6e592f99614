"""A build: scenes -> pairs -> shards, resumable, in local workers or on Ray, to a folder or a bucket.

:mod:`.run` (``run_build``: the output folder, resume, the executors), :mod:`.scene` (one scene: load, choose,
write; shared by the local pool and Ray), :mod:`.local` (scenes in local worker processes, their scoring in
chunks), :mod:`.ray` (scenes as Ray tasks), :mod:`.samples` (the stored images, depth and record of a pair),
:mod:`.shards` (webdataset shards, the per-scene done files), :mod:`.lock`, :mod:`.progress`, :mod:`.remote`
(fsspec URLs), :mod:`.pipelines` (named settings from ``pipelines.yaml``).

May import: the top-level modules of ``datagen``, :mod:`datagen.workers`, :mod:`datagen.sources`,
:mod:`datagen.training_pairs`; :mod:`oetr.geometry`, :mod:`oetr.data`.
"""
