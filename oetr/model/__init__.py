"""The OETR network: ``OETR("paper")`` or ``OETR("small")``, ``OETR.from_checkpoint(path)``."""

from .backbone import load_imagenet_weights
from .config import PRESETS, OETRConfig
from .oetr import OETR

__all__ = ["OETR", "PRESETS", "OETRConfig", "load_imagenet_weights"]
