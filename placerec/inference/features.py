"""Embeddings as a file: an appendable store of image descriptors, keyed by image content.

A store is a folder (``placerec embed MANIFEST --out FEATURES``; the hidden embedding cache holds
one per embedder and preprocessing)::

    FEATURES/
      features.json         header + list of shards (rewritten atomically on each append)
      shards/000001-1a2b3c4d.npz
      shards/000002-5e6f7a8b.npz

``features.json`` records the format and version, the embedder (``model``: spec, sha256 ``digest``
and config, as an index's ``meta.json`` does), the camera ``geometry``, ``input_size``, ``mean``,
``std``, ``bf16``, the dimension ``dim``, the key scheme, and ``shards``: ``[{"file", "count"}]`` in
the order they were written. Each shard is an ``.npz`` (no pickles) of ``keys`` (the blake2b-128 hex
digest of the image file's bytes), ``vecs`` (``[count, dim]`` float32), and per row the ``paths``
(resolved), ``sizes`` (bytes) and ``mtimes_ns`` of the file when it was embedded, for inspection.

Appending writes one new shard (atomically: temp file, flush, rename) and then the new
``features.json``; shards already written are never rewritten. Reading merges the shards in order;
a key in a later shard wins. Writers hold the lock ``.FEATURES.lock`` beside the folder from
reading the shard list to writing it back, so concurrent appends are never lost; readers take no
lock. A shard left by a writer killed before it listed it is removed by the next writer.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec import __version__
from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import atomic_path, write_json
from placerec.core.outputs import claim, folder
from placerec.data.omni import CameraGeometry
from placerec.models.embedder import LoadedModel, descriptor_text, model_record

log = logging.getLogger(__name__)

FORMAT = "placerec.features"
VERSION = 2  # 2: every shard's entry carries the digest of its keys and vectors
HEADER = "features.json"
SHARD_DIR = "shards"
SHARD_NAME = re.compile(r"^\d{6}-[0-9a-f]{8}\.npz$")
FEATURES = folder("features folder", HEADER, (SHARD_DIR,))
KEY_SCHEME = "blake2b-128 of the image file's bytes"


def default_cache_dir() -> Path:
    """``$PLACEREC_CACHE`` or ``~/.cache/placerec``."""
    env = os.environ.get("PLACEREC_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "placerec"


def file_key(path: Path) -> str:
    """The store key of an image file: blake2b-128 of its bytes (a changed file gets a new key).

    Raises:
        OSError: the file cannot be read.
    """
    h = hashlib.blake2b(digest_size=16)
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class StoreSpec:
    """What the vectors of a store depend on: the embedder (digest), its preprocessing, the geometry, and
    ``views``: 1 (one vector per image, as it is) or R, the R yaw-turned views' vectors side by side
    (``dim`` is then R x the embedder's; the hidden cache keeps them for yaw-searched queries)."""

    model: dict[str, Any]
    geometry: dict[str, Any]
    bf16: bool
    dim: int
    views: int = 1

    @classmethod
    def of(cls, model: LoadedModel, geometry: CameraGeometry, bf16: bool = False, views: int = 1) -> StoreSpec:
        # through JSON once, so a spec compares equal to one read back from a header
        return cls(model=json.loads(json.dumps(model_record(model))),
                   geometry=json.loads(json.dumps(geometry.to_dict())), bf16=bool(bf16),
                   dim=int(model.embedder.dim) * int(views), views=int(views))

    @property
    def digest(self) -> str:
        return str(self.model["digest"])

    def header(self) -> dict[str, Any]:
        cfg = self.model.get("config", {})
        return {"format": FORMAT, "version": VERSION, "digest": self.digest, "model": self.model,
                "geometry": self.geometry, "input_size": cfg.get("input_size"), "mean": cfg.get("mean"),
                "std": cfg.get("std"), "bf16": self.bf16, "dim": self.dim, "views": self.views,
                "key": KEY_SCHEME, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "placerec_version": __version__,
                "shards": []}


def cache_store_dir(cache_dir: str | Path, spec: StoreSpec) -> Path:
    """The hidden cache's store for one embedder digest, preprocessing, geometry and bf16 setting."""
    cfg = spec.model.get("config", {})
    parts = [spec.digest, cfg.get("input_size"), cfg.get("mean"), cfg.get("std"), spec.geometry, spec.bf16]
    key = json.dumps(parts + ([spec.views] if spec.views > 1 else []), sort_keys=True)  # 1 view: as before
    return Path(cache_dir) / "embeddings" / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".features")


def _damaged(path: Path, what: str, store: Path) -> PlacerecError:
    return PlacerecError(f"{path}: {what}; the features folder {store} is damaged: delete it (or name a new "
                         "--out/--features folder) and embed again")


class FeatureStore:
    """An embeddings folder (see the module docstring). Open with :meth:`open` or :meth:`create`."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        self.header = header
        self._keys: dict[str, tuple[int, int]] = {}  # key -> (shard number, row), later shards win
        self._shards: list[dict[str, np.ndarray]] = []
        self._loaded: list[str] = []  # shard file names read into _shards

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, path: str | Path) -> FeatureStore:
        """An existing store, its shards read.

        Raises:
            PlacerecError: missing, not a features folder, another format version, or a damaged shard.
        """
        path = Path(path)
        store = cls(path, _read_header(path))
        store.reload()
        return store

    @classmethod
    def create(cls, path: str | Path, spec: StoreSpec) -> FeatureStore:
        """Open the store at ``path``, creating it (empty) where the folder is new or empty.

        Raises:
            PlacerecError: ``path`` is a file or a folder holding other things
                (:func:`placerec.core.outputs.claim`), or a store made with another embedder, geometry
                or bf16 setting (:meth:`check`).
        """
        path = Path(path)
        try:
            claim(path, FEATURES, continues=True)  # appended to, never replaced
        except OptionError:
            if not path.is_dir():
                raise
            with _lock(path):  # another process may be making it: its header is written under this lock
                claim(path, FEATURES, continues=True)
        if not (path / HEADER).is_file():
            with _lock(path):
                if not (path / HEADER).is_file():
                    write_json(path / HEADER, spec.header())  # shards/ comes with the first shard
        store = cls.open(path)
        store.check(spec)
        return store

    def discard_if_empty(self, folder: bool) -> None:
        """Remove a store that holds no vector (its header, and with ``folder`` its folder where nothing else
        is there): a run that made it and then stopped leaves nothing that would refuse the next run's embedder."""
        with _lock(self.path):
            if len(FeatureStore.open(self.path)) == 0:
                (self.path / HEADER).unlink(missing_ok=True)
                for d in (self.path / SHARD_DIR, *([self.path] if folder else [])):
                    if d.is_dir() and not any(d.iterdir()):
                        d.rmdir()

    def check(self, spec: StoreSpec) -> None:
        """Refuse vectors that another embedder, geometry or bf16 setting made (one line naming both)."""
        h = self.header
        if h["digest"] != spec.digest:
            theirs = (h.get("model") or {}).get("spec", "?")
            a, b = (h.get("model") or {}).get("config") or {}, spec.model.get("config") or {}
            diff = [f"{k} {a.get(k)} vs {b.get(k)}" for k in ("backbone", "init", "input_size", "pooling", "stage",
                                                             "regions", "proj_dim") if a.get(k) != b.get(k)]
            raise PlacerecError(
                f"{self.path}: made by the embedder {theirs} (digest {str(h['digest'])[:12]}), not "
                f"{spec.model.get('spec')} (digest {spec.digest[:12]})"
                + (f" ({', '.join(diff)})" if diff else "")
                + "; use another features folder, or the embedder that made this one")
        if h.get("geometry") != spec.geometry:
            raise PlacerecError(
                f"{self.path}: embedded with the camera geometry {_geo_text(h.get('geometry'))}, not "
                f"{_geo_text(spec.geometry)}; give both runs the same geometry (camera.json beside the manifest, "
                "or --geometry), or use another features folder")
        if bool(h.get("bf16")) != spec.bf16:
            raise PlacerecError(f"{self.path}: embedded with {'--bf16' if h.get('bf16') else '--fp32'}; run with the "
                                "same setting or use another features folder")
        if int(h.get("views", 1)) != spec.views:
            raise PlacerecError(f"{self.path}: holds {h.get('views', 1)} yaw view(s) per image, not {spec.views}; "
                                "use another features folder")

    # ------------------------------------------------------------------ reading

    def reload(self) -> None:
        """Read the shard list again and load the shards not read yet (another writer may have added some)."""
        for _ in range(3):
            header = _read_header(self.path)
            try:
                self._load_new(header)
                self.header = header
                return
            except FileNotFoundError as e:  # the folder was replaced between reading the list and a shard
                missing = Path(str(e.filename or "")).name or "?"
                continue
        raise _damaged(self.path / HEADER, f"lists a shard that does not exist ({missing})", self.path)

    def _load_new(self, header: dict[str, Any]) -> None:
        names = [str(s.get("file")) for s in header["shards"]]
        if names[: len(self._loaded)] != self._loaded:  # not an extension of what we read: start over
            self._keys, self._shards, self._loaded = {}, [], []
        for entry in header["shards"][len(self._loaded):]:
            name = str(entry.get("file"))
            try:
                count = int(entry.get("count", -1))
            except (TypeError, ValueError):
                raise _damaged(self.path / HEADER, f"a shard's count is {entry.get('count')!r}", self.path) from None
            shard = _read_shard(self.path, name, count, int(header["dim"]), str(entry.get("blake2b")))
            n = len(self._shards)
            self._shards.append(shard)
            self._loaded.append(name)
            for row, k in enumerate(shard["keys"].tolist()):
                self._keys[k] = (n, row)

    def __len__(self) -> int:
        return len(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._keys

    @property
    def dim(self) -> int:
        return int(self.header["dim"])

    def get(self, key: str) -> np.ndarray | None:
        """The stored vector of ``key`` (``[dim]`` float32), or None."""
        hit = self._keys.get(key)
        return None if hit is None else self._shards[hit[0]]["vecs"][hit[1]]

    def entries(self) -> tuple[list[str], np.ndarray, list[str]]:
        """Every stored ``(keys, vectors [N, dim] float32, paths)`` after merging (later shards win)."""
        keys = list(self._keys)
        vecs = np.zeros((len(keys), self.dim), np.float32)
        paths = []
        for i, k in enumerate(keys):
            s, r = self._keys[k]
            vecs[i] = self._shards[s]["vecs"][r]
            paths.append(str(self._shards[s]["paths"][r]))
        return keys, vecs, paths

    # ------------------------------------------------------------------ writing

    def append(self, keys: Sequence[str], vecs: np.ndarray, files: Sequence[Path] | None = None) -> int:
        """Add vectors as one new shard; keys already stored (by this or any other writer) are left out.

        Returns the number of vectors written. ``files`` (one per key) records each image's path, size and
        modification time for inspection.
        """
        vecs = np.asarray(vecs, dtype=np.float32).reshape(len(keys), -1)
        if len(keys) and vecs.shape[1] != self.dim:
            raise PlacerecError(f"{self.path}: holds {self.dim}-d vectors, not {vecs.shape[1]}-d ones")
        with _lock(self.path):
            self.reload()  # what other writers added since we read
            _remove_orphans(self.path, self.header)
            seen: set[str] = set()
            rows = []
            for i, k in enumerate(keys):
                if k not in self._keys and k not in seen:
                    seen.add(k)
                    rows.append(i)
            if not rows:
                return 0
            paths, sizes, mtimes = [], [], []
            for i in rows:
                f = Path(files[i]) if files is not None else None
                try:
                    st = f.stat() if f is not None else None
                except OSError:
                    st = None
                paths.append(str(f.resolve()) if f is not None else "")
                sizes.append(st.st_size if st else -1)
                mtimes.append(st.st_mtime_ns if st else -1)
            shard = {"keys": np.array([keys[i] for i in rows], dtype=str), "vecs": vecs[rows],
                     "paths": np.array(paths, dtype=str), "sizes": np.array(sizes, np.int64),
                     "mtimes_ns": np.array(mtimes, np.int64)}
            name = f"{SHARD_DIR}/{len(self.header['shards']) + 1:06d}-{secrets.token_hex(4)}.npz"
            with atomic_path(self.path / name) as tmp:
                with tmp.open("wb") as fh:
                    np.savez(fh, **shard)  # type: ignore[arg-type]
            header = dict(self.header)
            header["shards"] = [*self.header["shards"], {"file": name, "count": len(rows),
                                                         "blake2b": shard_digest(shard["keys"], shard["vecs"])}]
            write_json(self.path / HEADER, header)
            self.reload()
        return len(rows)

    # ------------------------------------------------------------------ inspection

    def info(self) -> dict[str, Any]:
        """What ``placerec embed info`` prints."""
        h = self.header
        g = h.get("geometry") or {}
        return {"path": str(self.path), "vectors": len(self), "dim": self.dim, "digest": str(h["digest"])[:12],
                "model": (h.get("model") or {}).get("spec"), "input_size": h.get("input_size"),
                "bf16": bool(h.get("bf16")), "shards": len(h["shards"]),
                "rows": int(sum(int(s.get("count", 0)) for s in h["shards"])),
                "geometry": {k: g.get(k) for k in ("cx", "cy", "r_outer", "r_inner", "width", "height")},
                "key": h.get("key"), "created": h.get("created"), "placerec_version": h.get("placerec_version")}


def _geo_text(g: Any) -> str:
    g = g if isinstance(g, dict) else {}
    nums = ",".join(f"{g.get(k)}" if not isinstance(g.get(k), (int, float)) else f"{g.get(k):g}"
                    for k in ("cx", "cy", "r_outer", "r_inner"))
    return f"cx,cy,r_outer,r_inner={nums} ({g.get('width')}x{g.get('height')})"


def _lock(path: Path) -> Any:
    from placerec.index.store import index_lock

    return index_lock(path, what="features folder")


def embedder_of(path: str | Path) -> dict[str, Any]:
    """``build_index`` keywords (model, weights, input_size, pooling, photometric, descriptor) that rebuild the
    embedder a features folder was made with, so ``index build --features F`` needs no ``--model``."""
    from placerec.models.registry import BACKBONES

    rec = _read_header(Path(path)).get("model") or {}
    source, cfg = rec.get("spec"), rec.get("config") or {}
    if not isinstance(source, str):
        raise _damaged(Path(path) / HEADER, "its model record has no spec", Path(path))
    if source not in BACKBONES:
        return {"model": source}
    init = str(cfg.get("init", "random"))
    return {"model": source, "weights": init[len("file:"):] if init.startswith("file:") else init,
            "input_size": cfg.get("input_size"), "pooling": cfg.get("pooling", "gem"),
            "photometric": cfg.get("photometric", "model"), "descriptor": descriptor_text(cfg)}


def _read_header(path: Path) -> dict[str, Any]:
    f = path / HEADER
    if not f.is_file():
        if not path.exists():
            raise PlacerecError(f"{path}: no such features folder; write one with placerec embed MANIFEST --model M "
                                f"--out {path}")
        raise PlacerecError(f"{path}: not a placerec features folder (no {HEADER}); name a folder written by "
                            "placerec embed")
    try:
        h = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise _damaged(f, f"unreadable ({type(e).__name__})", path) from None
    if not isinstance(h, dict) or h.get("format") != FORMAT:
        raise PlacerecError(f"{f}: not a placerec features header; name a folder written by placerec embed")
    if h.get("version") != VERSION:
        raise PlacerecError(f"{f}: features format version {h.get('version')}, this placerec reads {VERSION}; "
                            "embed again into a new folder")
    ok = (isinstance(h.get("digest"), str) and isinstance(h.get("dim"), int) and h["dim"] > 0
          and isinstance(h.get("shards"), list) and all(isinstance(s, dict) for s in h["shards"]))
    if not ok:
        raise _damaged(f, "a field (digest, dim or shards) is missing or wrong", path)
    return h


def shard_digest(keys: np.ndarray, vecs: np.ndarray) -> str:
    """blake2b of a shard's keys and vectors: what its header entry records, checked on every read, so
    that vectors changed on disk (a hand-edited or bit-rotted shard) are never used as embeddings."""
    h = hashlib.blake2b(digest_size=16)
    h.update("\n".join(keys.tolist()).encode())
    h.update(np.ascontiguousarray(vecs, np.float32).tobytes())
    return h.hexdigest()


def _read_shard(store: Path, name: str, count: int, dim: int, digest: str) -> dict[str, np.ndarray]:
    f = store / name
    if not name.startswith(f"{SHARD_DIR}/") or "/.." in name:
        raise _damaged(store / HEADER, f"names a shard outside {SHARD_DIR}/ ({name!r})", store)
    try:
        with np.load(f, allow_pickle=False) as z:
            shard = {k: z[k] for k in ("keys", "vecs", "paths", "sizes", "mtimes_ns")}
    except FileNotFoundError:
        raise
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError, KeyError ...: a truncated or foreign file
        raise _damaged(f, f"not a readable features shard (truncated? {type(e).__name__})", store) from None
    v = shard["vecs"]
    n = len(shard["keys"])
    if v.dtype != np.float32 or v.shape != (n, dim) or count != n or any(len(shard[k]) != n for k in shard):
        raise _damaged(f, f"holds {v.shape} {v.dtype} vectors for {n} keys, the header says {count} x {dim} float32",
                       store)
    if shard_digest(shard["keys"], v) != digest:
        raise _damaged(f, "its vectors are not the ones written (their digest differs from the header's)", store)
    return shard


def _remove_orphans(path: Path, header: dict[str, Any]) -> None:
    """Shards and temp files of writers killed before they listed them (call under the lock)."""
    listed = {Path(str(s.get("file"))).name for s in header["shards"]}
    folder = path / SHARD_DIR
    if not folder.is_dir():
        return
    for f in folder.iterdir():  # only names a writer gives (NNNNNN-xxxxxxxx.npz): a file of the user's stays
        if f.name not in listed and (SHARD_NAME.match(f.name) or (f.name.startswith(".") and f.name.endswith(".tmp"))):
            log.debug("removing %s (left by a killed writer)", f)
            f.unlink(missing_ok=True)


def open_cache_store(cache_dir: str | Path, spec: StoreSpec) -> FeatureStore | None:
    """The hidden cache's store for ``spec`` (created when new). A damaged one is only a lost speed-up: it is
    removed with a warning and started again; None when the cache cannot be written at all."""
    path = cache_store_dir(cache_dir, spec)
    try:
        return FeatureStore.create(path, spec)
    except PlacerecError as e:
        log.warning("embedding cache %s is unusable (%s); starting it again", path, str(e).split("; ")[0])
    except OSError as e:
        log.warning("embedding cache %s cannot be opened (%s); not caching", path, e)
        return None
    try:
        with _lock(path):
            shutil.rmtree(path, ignore_errors=True)
        return FeatureStore.create(path, spec)
    except (PlacerecError, OSError) as e:
        log.warning("embedding cache %s cannot be rebuilt (%s); not caching", path, e)
        return None
