"""Layer 6, learning: the trainer (one loop for every task: logs, plots, checkpoints, exact resume),
the tasks it trains (:mod:`placerec.training.tasks`), the radial-patch pretext
(:mod:`~placerec.training.pretext`), the commands' stages (:mod:`~placerec.training.pretrain`,
:mod:`~placerec.training.train`, :mod:`~placerec.training.adapt`), a model's initialisation
(:mod:`~placerec.training.init`) and the named budgets (:mod:`~placerec.training.presets`).

May import: the layers below it (core, data, models, synth, index, inference).
"""
