"""Layer 7, measuring: recall@k, accuracy, metric error and latency of any localizer
(:mod:`~placerec.evaluation.evaluate`), the one report writer (:mod:`~placerec.evaluation.report`),
preprocessing comparisons (:mod:`~placerec.evaluation.compare`) and the plots
(:mod:`~placerec.evaluation.plots`).

May import: the layers below it (core, data, models, synth, index, inference, training).
"""
