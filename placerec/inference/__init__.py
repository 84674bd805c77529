"""Layer 5, answering: images in, places out.

How an embedder runs (:mod:`~placerec.inference.options`, :mod:`~placerec.inference.backends`: torch,
ONNX Runtime, bf16, int8 in :mod:`~placerec.inference.quantize`), batch embedding through the features
store and cache (:mod:`~placerec.inference.embed`, :mod:`~placerec.inference.features`), the
:class:`~placerec.inference.localizer.Localizer` interface with its index
(:mod:`~placerec.inference.query`) and checkpoint (:mod:`~placerec.inference.predict`) implementations,
k-NN voting (:mod:`~placerec.inference.vote`) and building an index of images
(:mod:`~placerec.inference.build`).

May import: the layers below it (core, data, models, synth, index).
"""
