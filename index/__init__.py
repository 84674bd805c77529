"""Faiss index directories of reference embeddings and their positions (docs/DESIGN.md §2)."""

from placerec.index.store import INDEX_FORMAT, INDEX_VERSION, PlaceIndex, choose_factory, search_exact

__all__ = ["INDEX_FORMAT", "INDEX_VERSION", "PlaceIndex", "choose_factory", "search_exact"]
