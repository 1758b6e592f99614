"""Overlap-guided matching: what the boxes of a pair buy a matcher.

:func:`.guide.guide_pair` is the one entry point (the policy a mode is matched with, the margin rule, the pair's
long side); :mod:`.matching` (crop both images to their boxes, match, map back: the paper's inference, and the
always-guided policy), :mod:`.check` (the checked policy: keep the guided result only where it is verifiably
better), :mod:`.plain_reuse` (the checked policy's crops matched on what its plain pass found), :mod:`.first_pass`
(boxes from a cheap first matching pass, the baseline users try first), :mod:`.modes` (the overlap modes ``none``,
``gt``, ``model``, ``matches`` and the boxes each guides with), :mod:`.shared_keypoints` (keypoints detected once
per image, so that matches chain into tracks), :mod:`.settings` (what ``oetr evaluate``, ``oetr match`` and
training's validation tell guided matching alike).

May import: :mod:`oetr.geometry`, :mod:`oetr.matchers`, :mod:`oetr.utils`. Not the evaluation (``oetr match``
guides without it): what a mode reads of a pair is a protocol of :mod:`.modes`.
"""
