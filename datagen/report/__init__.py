"""What scenes and builds look like: contact sheets of a scene (:mod:`.preview`), pairs drawn from the shards
(:mod:`.show`), overlap and scale statistics (:mod:`.stats`) and the text tables ``datagen`` prints
(:mod:`.tables`).

May import: the top-level modules of ``datagen``; :mod:`oetr.geometry`, :mod:`oetr.data`, :mod:`oetr.utils`.
Not :mod:`datagen.build`: a report reads what a build wrote.
"""
