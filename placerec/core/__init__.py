"""Layer 0, the floor: what every other layer needs and nothing domain-specific.

One-line user errors (:mod:`~placerec.core.errors`), atomic writes and torch files
(:mod:`~placerec.core.io`), the write rule every command obeys (:mod:`~placerec.core.outputs`),
progress bars (:mod:`~placerec.core.progress`), worker processes (:mod:`~placerec.core.workers`) and
figures (:mod:`~placerec.core.figures`).

May import: nothing of placerec but the top package's ``__version__``.
"""
