"""oetr: overlap estimation to guide local feature matching (the network, inference, guided
matching and evaluation metrics).

Importing ``oetr`` is cheap; heavy parts (torch models, matchers) load when first used.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("oetr")
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"
