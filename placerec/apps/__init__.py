"""Layer 11, the entry points that put the layers together: what a path names and one function per
verb for any target (:mod:`~placerec.apps.targets`), the long-running query service
(:mod:`~placerec.apps.serve`) and the whole pipeline on built-in data (:mod:`~placerec.apps.demo`).

May import: every layer of the library; :mod:`placerec.cli` imports it, and ``import placerec`` gives the
functions of :mod:`~placerec.apps.api` (the Python API).
"""
