"""Leaf helpers that the folders above share: the torch device chosen from a user's text (:mod:`.device`),
pretrained weights found inside registry wheels without importing them (:mod:`.wheels`), the drawing
helpers of every picture the toolkit writes (:mod:`.drawing`), the numbered lines of a pairs file of any
format (:mod:`.text_fields`), output files written whole or not at all, and their errors in one line
(:mod:`.files`), and SIGTERM handled as Ctrl-C by the command lines (:mod:`.signals`).

May import: nothing of ``oetr`` (the lowest folder).
"""
