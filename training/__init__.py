"""training: Lightning training of OETR on datagen's webdataset shards (``oetr-train``).

Modules: :mod:`.data` (the LightningDataModule over shards), :mod:`.processing` (a decoded sample -> tensors),
:mod:`.augment`, :mod:`.module` (the LightningModule), :mod:`.callbacks`, :mod:`.cli` (LightningCLI).

May import: ``oetr`` and ``datagen``; nothing imports ``training``.
"""
