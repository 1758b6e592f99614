"""Overlap-guided matching: crops to boxes, the first-pass boxes, the modes, the check."""
