"""Layer 8, sequences: localising a robot over its frames. The particle filter
(:mod:`~placerec.tracking.filter`) and the sequence matcher (:mod:`~placerec.tracking.seqmatch`) share
the places and fixes of :mod:`~placerec.tracking.places`; :mod:`~placerec.tracking.track` feeds them an
image localizer's candidates, :mod:`~placerec.tracking.report` scores and writes a tracked run.

May import: the layers below it (core ... evaluation).
"""
