"""The OETR network: ``OETR("paper")`` or ``OETR("small")``, ``OETR.from_checkpoint(path)``; ``OETR("official")``
and the official code's ``oetr.pth`` are the official network (:mod:`.official`, :mod:`.official_weights`).

Also the network's inputs (:mod:`.inference`), its checkpoint files (:mod:`.checkpoint`) and its training loss
(:mod:`.losses`).

May import: :mod:`oetr.utils`, :mod:`oetr.geometry`.
"""

from .backbone import load_imagenet_weights
from .config import PRESETS, OETRConfig
from .oetr import OETR
from .official import OfficialOETR  # registers the official architecture (oetr.NETWORKS)

__all__ = ["OETR", "PRESETS", "OETRConfig", "OfficialOETR", "load_imagenet_weights"]
