"""A hand-off to 6-DoF localisation: hloc's retrieval pairs (``query --pairs``, ``evaluate --pairs``).

hloc (and COLMAP's matcher through it) matches and localises each query against the references a
retrieval step shortlists. Its pairs file is plain text, one ``QUERY REFERENCE`` line per pair, each
name relative to its side's image root: here the references' is the folder of the manifest the index
was built from, the queries' the folder of their manifest (``evaluate``) or the deepest folder
holding every query image (``query``). Pass those folders to hloc's ``extract_features`` as
``image_dir``. The first ``k`` neighbours of each query are written, best first. Names with white
space are refused: hloc splits lines on it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from placerec.core.errors import OptionError
from placerec.core.io import write_text
from placerec.core.outputs import Kind, claim, text_head


def _own(path: Path) -> str | None:
    head = text_head(path)
    if head is None:
        return "not a text file"
    lines = [ln for ln in head.splitlines()[:-1] or head.splitlines() if ln.strip()]
    if any(len(ln.split()) != 2 for ln in lines):
        return "not a pairs file of two names a line"
    return None


PAIRS = Kind("pairs file", False, _own)


def claim_pairs(out: str | Path, inputs: Iterable[str | Path | None], overwrite: bool) -> Path:
    return claim(out, PAIRS, inputs, overwrite, option="--pairs")


def reference_root(loc: object) -> Path:
    """The folder reference names are relative to: that of the manifest the index was built from."""
    index = getattr(loc, "index", None)
    meta = getattr(index, "meta", None) or {}
    if "manifest" not in meta:
        raise OptionError(f"{getattr(loc, 'source', 'the target')}: --pairs needs an index of reference images "
                          "(a classifier has no references to pair with)")
    m = Path(meta["manifest"])
    return m if m.is_dir() else m.parent


def _name(path: str | Path, root: Path) -> str:
    name = Path(os.path.relpath(Path(path).resolve(), root.resolve())).as_posix()
    if any(c.isspace() for c in name):
        raise OptionError(f"{path}: a name with white space, which hloc's pairs format cannot hold; rename the file")
    return name


def write_pairs(out: str | Path, loc: object, results: list, query_root: Path | None = None) -> Path:
    """Write ``results``' first ``k`` neighbours as hloc pairs (see the module); returns ``out``."""
    ref_root = reference_root(loc)
    if query_root is None:
        parents = [str(Path(r.query).resolve().parent) for r in results]
        query_root = Path(os.path.commonpath(parents)) if parents else Path.cwd()
    k = int(getattr(loc, "k", 5))
    lines = []
    for r in results:
        q = _name(r.query, query_root)
        for n in r.neighbors[:k]:
            if n.get("path"):
                lines.append(f"{q} {_name(n['path'], ref_root)}")
    return write_text(out, "".join(f"{ln}\n" for ln in lines))
