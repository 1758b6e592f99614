"""Leaf helpers that the folders above share: the torch device chosen from a user's text (:mod:`.device`),
pretrained weights found inside registry wheels without importing them (:mod:`.wheels`), the drawing
helpers of every picture the toolkit writes (:mod:`.drawing`), and the numbered lines of a pairs file of any
format (:mod:`.pairs_text`).

May import: nothing of ``oetr`` (the lowest folder).
"""
