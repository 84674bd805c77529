"""Layer 3, the built-in data: a synthetic omnidirectional warehouse rendered through any camera model,
with its UWB, 60 GHz and LiDAR sensors and its drives (docs/DESIGN.md §9).

May import: :mod:`placerec.core`, :mod:`placerec.data`, :mod:`placerec.models`.
"""

from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene, render_dataset

__all__ = ["SceneConfig", "WarehouseScene", "render_dataset"]
