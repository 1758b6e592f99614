"""Cameras, poses and the geometry on them: pinhole maths, two views, boxes, visibility."""
