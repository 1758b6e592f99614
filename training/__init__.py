"""training: Lightning training of OETR on datagen's webdataset shards (``oetr-train``)."""
