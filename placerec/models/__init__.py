"""Layer 2, the networks: backbones (ResNet18, EfficientNet-Lite0), pooling, the embedder and its
checkpoint format (:mod:`~placerec.models.embedder`), task heads and the sensor encoders.

May import: :mod:`placerec.core`, :mod:`placerec.data`.
"""
