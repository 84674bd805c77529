"""placerec: where is the robot, from one omnidirectional image.

Stages (one module each): :mod:`placerec.data.manifest` (inputs), :mod:`placerec.data.omni`
(image geometry and preprocessing), :mod:`placerec.data.camera` (a data set's camera geometry),
:mod:`placerec.models` (backbones and embedders), :mod:`placerec.inference.backends` (ONNX Runtime or
torch), :mod:`placerec.inference.features` (the appendable embeddings store, also the cache),
:mod:`placerec.inference.embed` (batch embedding through the store), :mod:`placerec.index` (Faiss
index directories), :mod:`placerec.inference.vote` (kNN voting), :mod:`placerec.evaluation.evaluate`
(recall@k and localisation metrics) and :mod:`placerec.synth` (the built-in
synthetic warehouse).
"""

__version__ = "0.1.0"
