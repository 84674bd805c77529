"""Layer 1, the inputs: what a data set is, before any network sees it.

Manifests and their labels (:mod:`~placerec.data.manifest`), the cell grid (:mod:`~placerec.data.grid`),
omnidirectional image geometry and preprocessing (:mod:`~placerec.data.omni`), a data set's camera
(:mod:`~placerec.data.camera`), augmentation (:mod:`~placerec.data.augment`), public benchmark folders
(:mod:`~placerec.data.layouts`), ingesting other formats (:mod:`~placerec.data.ingest`) and sequences of
frames with their odometry (:mod:`~placerec.data.sequences`).

May import: :mod:`placerec.core`.
"""
