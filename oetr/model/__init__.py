"""The OETR network: ``OETR("paper")`` or ``OETR("small")``, ``OETR.from_checkpoint(path)``.

Also the network's inputs (:mod:`.inference`), its checkpoint files (:mod:`.checkpoint`) and its training loss
(:mod:`.losses`).

May import: :mod:`oetr.utils`, :mod:`oetr.geometry`.
"""

from .backbone import load_imagenet_weights
from .config import PRESETS, OETRConfig
from .oetr import OETR

__all__ = ["OETR", "PRESETS", "OETRConfig", "load_imagenet_weights"]
