"""Trainable tasks, one short module each, all implementing :class:`placerec.training.trainer.Task`.

- :mod:`~placerec.training.tasks.pretext`: the radial-patch pretext (self-supervised, unlabelled images);
- :mod:`~placerec.training.tasks.classify`: one output per place, cross-entropy;
- :mod:`~placerec.training.tasks.regress`: x,y in metres, SmoothL1;
- :mod:`~placerec.training.tasks.embed`: a retrieval embedding (classifier over places, or triplets).

The labelled ones share :mod:`~placerec.training.tasks.labelled` (data, loaders, checkpoint fields). A
new task (another sensor, another label) is a new module here plus a line in ``LABELLED``.
"""

from __future__ import annotations

from placerec.training.tasks.classify import ClassifyTask
from placerec.training.tasks.embed import EmbedTask
from placerec.training.tasks.labelled import LabelledTask
from placerec.training.tasks.regress import RegressTask

LABELLED: dict[str, type[LabelledTask]] = {"classify": ClassifyTask, "regress": RegressTask, "embed": EmbedTask}

__all__ = ["LABELLED", "ClassifyTask", "EmbedTask", "LabelledTask", "RegressTask"]
