"""A scene's pairs: candidates, ground-truth overlap, selection, sampling, splits."""
