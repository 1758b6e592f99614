"""What overlap guidance buys, measured (``oetr evaluate``, ``oetr box-report``).

:mod:`.pair_stream` (the :class:`~.pair_stream.Pair` type, a stream of them, and each pair's outcome per mode),
:mod:`.inputs` (shards and pairs files read into pairs), :mod:`.ground_truth_files` (SuperGlue's and OETR-assets'
files), :mod:`.strecha` (the EPFL benchmark as one), :mod:`.settings`, :mod:`.runner` (match every pair in every mode,
measure), :mod:`.metrics` (pose AUC, precision, matching score, mAA), :mod:`.cache` (matches cached per pair
and mode), :mod:`.report` (JSON, markdown, plots) and :mod:`.box_report` (box accuracy of a checkpoint).

May import: every folder below :mod:`oetr.cli` but :mod:`oetr.pair_selection`, :mod:`oetr.hloc`, :mod:`oetr.sfm` (it
needs none of them).
"""
