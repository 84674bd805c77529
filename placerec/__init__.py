"""placerec: where is the robot, from one omnidirectional image.

Stages (one module each): :mod:`placerec.manifest` (inputs), :mod:`placerec.omni`
(camera geometry and preprocessing), :mod:`placerec.models` (backbones and embedders),
:mod:`placerec.embed` (batch embedding with a cache), :mod:`placerec.index` (Faiss
index directories), :mod:`placerec.vote` (kNN voting), :mod:`placerec.evaluate`
(recall@k and localisation metrics) and :mod:`placerec.synth` (the built-in
synthetic warehouse).
"""

__version__ = "0.1.0"
