"""Cameras, poses and the geometry on them: the one vocabulary every part of the toolkit speaks.

:mod:`.cameras` (``Camera``, ``Pose``, ``PairGeometry``), :mod:`.pinhole` (projection, epipolar maths, pose
errors in numpy), :mod:`.two_view` (the RANSAC inliers of two images), :mod:`.estimators` (relative-pose
estimators behind one protocol), :mod:`.homography` (exact boxes of planar views), :mod:`.visibility` (the
ground-truth overlap test) and :mod:`.boxes` (boxes, IoU, the scale ratio of the paper's Eq. 5).

May import: nothing of ``oetr`` (numpy, OpenCV, PoseLib only).
"""
