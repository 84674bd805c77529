"""placerec: where is the robot, from one omnidirectional image.

Stages (one module each): :mod:`placerec.manifest` (inputs), :mod:`placerec.omni`
(image geometry and preprocessing), :mod:`placerec.camera` (a data set's camera geometry),
:mod:`placerec.models` (backbones and embedders), :mod:`placerec.backends` (ONNX Runtime or
torch), :mod:`placerec.features` (the appendable embeddings store, also the cache),
:mod:`placerec.embed` (batch embedding through the store), :mod:`placerec.index` (Faiss
index directories), :mod:`placerec.vote` (kNN voting), :mod:`placerec.evaluate`
(recall@k and localisation metrics) and :mod:`placerec.synth` (the built-in
synthetic warehouse).
"""

__version__ = "0.1.0"
