"""Changed appearances of a rendered view: night, thermal-like, low texture."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.synth.appearance import changed_appearance


def test_changed_appearances_darken_drop_colour_or_flatten_and_keep_the_size():
    rng = np.random.default_rng(0)
    image = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
    night = changed_appearance(image, "night", rng)
    thermal = changed_appearance(image, "thermal", rng)
    flat = changed_appearance(image, "low-texture", rng)
    assert night.shape == thermal.shape == flat.shape == image.shape
    assert night.mean() < 0.6 * image.mean()
    assert (thermal[..., 0] == thermal[..., 1]).all() and (thermal[..., 1] == thermal[..., 2]).all()
    flat_gradient, gradient = (np.abs(np.diff(x.astype(float), axis=1)).mean() for x in (flat, image))
    assert flat_gradient < 0.3 * gradient
    assert (changed_appearance(image, "same", rng) == image).all()
    with pytest.raises(ValueError, match="appearance must be one of"):
        changed_appearance(image, "infrared", rng)
