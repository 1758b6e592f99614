"""Leaf helpers that the folders above share: the torch device chosen from a user's text (:mod:`.device`),
pretrained weights found inside registry wheels without importing them (:mod:`.wheels`), and the drawing
helpers of every picture the toolkit writes (:mod:`.drawing`).

May import: nothing of ``oetr`` (the lowest folder).
"""
