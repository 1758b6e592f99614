"""The shard format and its readers: the contract between datagen, training and evaluation.

:mod:`.records` (the pair record and the sample layout), :mod:`.record_checks` (the checks every record passes:
shards are untrusted input), :mod:`.shard_specs` (which shards a spec names), :mod:`.shard_samples` (what a raw
sample decodes to, what a reader skips), :mod:`.images` (decoding images, the pixel limit) and
:mod:`.object_store` (an object store's errors in one line).

May import: :mod:`oetr.geometry`.
"""
