"""Layer 4, the Faiss layer: index directories of reference embeddings with their positions, written
whole or not at all, locked against concurrent writers (docs/DESIGN.md §2).

May import: :mod:`placerec.core`, :mod:`placerec.data`.
"""

from placerec.index.store import INDEX_FORMAT, INDEX_VERSION, PlaceIndex, choose_factory, search_exact

__all__ = ["INDEX_FORMAT", "INDEX_VERSION", "PlaceIndex", "choose_factory", "search_exact"]
