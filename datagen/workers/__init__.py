"""Worker processes that never outlive the command that started them.

:mod:`.pool` (a pool of fresh interpreters running ``"module:function"`` tasks), :mod:`.worker` (what each of
them runs), :mod:`.processes` (the parent-death signal). Used by the build and by ``datagen synth``.

May import: nothing of ``datagen`` or ``oetr``.
"""
