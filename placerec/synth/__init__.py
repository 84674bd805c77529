"""The built-in synthetic omnidirectional warehouse (docs/DESIGN.md §9)."""

from placerec.synth.warehouse import SceneConfig, WarehouseScene, render_dataset

__all__ = ["SceneConfig", "WarehouseScene", "render_dataset"]
