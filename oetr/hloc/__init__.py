"""hloc's files and the match step that writes them (``oetr match``), so that hloc and COLMAP read our matches.

:mod:`.io` (``features.h5``, ``matches.h5``), :mod:`.h5_checks` (their datasets checked before they are read:
the files are untrusted), :mod:`.pair_lists` (``pairs.txt``: made and read), :mod:`.match` (every
pair of a pairs file matched, guided by overlap boxes), :mod:`.match_outputs` (its files, one commit) and
:mod:`.keypoint_pool` (one keypoint set per image from matches found pair by pair).

May import: :mod:`oetr.utils`, :mod:`oetr.geometry`, :mod:`oetr.data`, :mod:`oetr.model`, :mod:`oetr.matchers`,
:mod:`oetr.guidance`.
"""
