"""A Faiss index made of shards: Faiss's recipe for indexes built on many machines, without the machines.

The engine-independent half of ``index build --engine ray`` (:mod:`placerec.inference.distributed` runs it
on Ray): an IVF is trained once on a sample (:func:`train`), each shard of the vectors is added to a copy of
that trained index with its global ids (:func:`fill`, one task per shard), and the shards' inverted lists are
merged into one index (:func:`merge`), which holds exactly what one process adding every vector to the same
trained index would. An exact ``Flat`` index shards too (each shard a contiguous block of rows, merged by
concatenation). Graph indexes (``HNSW``) cannot be merged and are refused.

Shards are kept in the index directory (``shards/NNN.faiss``, listed in ``meta.json``'s ``engine`` with
their first id, count and SHA-256, and the trained quantiser's SHA-256), so that ``serve --engine ray`` can
hold one per actor and merge their top-k (:func:`merge_results`, Faiss's ``ResultHeap``): with the same
quantiser and ``nprobe`` every shard scans the same lists the merged index scans, so the merged top-k is the
merged index's.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.index.store import (
    AUTO_FLAT_LIMIT,
    SHARD_DIR,
    make_faiss,
    set_search_params,
    shard_records,
    trained_index,
)

__all__ = ["BLOCK", "SHARD_DIR", "PartFile", "auto_factory", "digest", "empty_copy", "file_digest", "fill",
           "fill_part", "from_bytes", "kind", "make_faiss", "merge", "merge_on_disk", "merge_results",
           "quantiser_digest", "sample_parts", "shard_record", "shard_records", "to_bytes", "train", "ShardActor",
           "block_rows", "exact_neighbours", "fill_part_task", "fill_task", "flat_parts", "peak_rss", "rows_of_parts"]

SAMPLE = 256  # training vectors per inverted list at most (Faiss warns above 256)


def kind(factory: str) -> str:
    """``flat``, ``ivf`` or ``auto`` (:func:`auto_factory` picks one of them by size): how a factory string
    shards, or a one-line refusal (a bad string too)."""
    f = factory.replace(" ", "")
    if f == "auto":
        return "auto"
    if f in ("Flat", "IDMap,Flat"):
        return "flat"
    if faiss.try_extract_index_ivf(make_faiss(f, 8)) is not None:
        return "ivf"
    raise OptionError(f"--factory {factory} cannot be sharded (--engine ray merges inverted lists): use Flat, "
                      "IVF<n>,Flat, IVF<n>_HNSW32,Flat or IVF<n>,PQ<m>, or --engine local")


def to_bytes(index: faiss.Index) -> bytes:
    return faiss.serialize_index(index).tobytes()


def from_bytes(data: bytes) -> faiss.Index:
    return faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def check_shards(index_dir: Path, records: list[dict[str, Any]]) -> None:
    """Every shard file ``meta.json`` lists is there with the SHA-256 it recorded (``index add`` checks before
    it embeds: an index with a damaged shard is not extended, it is rebuilt)."""
    for r in records:
        path = index_dir / str(r.get("file", ""))
        try:
            ok = digest(path.read_bytes()) == r.get("sha256")
        except OSError:
            ok = False
        if not ok:
            raise PlacerecError(f"{path}: missing or damaged (its SHA-256 is not the one in meta.json); rebuild the "
                                "index (placerec index build --engine ray)")


def train(factory: str, vectors: np.ndarray, seed: int = 0) -> faiss.Index:
    """The empty index of ``factory``, trained (:func:`placerec.index.store.trained_index`) on a sample of
    ``vectors``: at most :data:`SAMPLE` per inverted list, all of them where there are fewer.

    Raises:
        PlacerecError: fewer vectors than the index has lists.
    """
    ivf = faiss.try_extract_index_ivf(make_faiss(factory, int(vectors.shape[1])))
    if ivf is None:  # flat: nothing to train
        return trained_index(factory, vectors)
    n = len(vectors)
    take = min(n, SAMPLE * int(ivf.nlist))
    rows = np.sort(np.random.default_rng(seed).choice(n, size=take, replace=False)) if take < n else np.arange(n)
    return trained_index(factory, np.ascontiguousarray(vectors[rows], dtype=np.float32))


def fill(trained: bytes, vectors: np.ndarray, first_id: int) -> bytes:
    """A shard: ``vectors`` added to a copy of the trained index, ids ``first_id ...`` (serialised)."""
    index = from_bytes(trained)
    v = np.ascontiguousarray(vectors, dtype=np.float32)
    if faiss.try_extract_index_ivf(index) is not None:
        index.add_with_ids(v, np.arange(first_id, first_id + len(v), dtype=np.int64))
    else:
        index.add(v)  # a flat shard: ids are rows, offset by first_id when results are merged
    return to_bytes(index)


def merge(trained: bytes, shards: list[tuple[int, bytes]]) -> faiss.Index:
    """One index of every shard (``(first_id, shard bytes)``, in id order): inverted lists merged into the
    trained IVF, or flat shards concatenated."""
    base = from_bytes(trained)
    ivf = faiss.try_extract_index_ivf(base)
    expected = 0
    for first, data in sorted(shards, key=lambda s: s[0]):
        if first != expected:
            raise PlacerecError(f"shards do not cover the ids in order (a shard starts at {first}, not {expected})")
        part = from_bytes(data)
        count = int(part.ntotal)  # merge_from empties the shard it takes from
        if ivf is not None:
            ivf.merge_from(faiss.extract_index_ivf(part), 0)  # ids kept as they are (global)
        else:
            base.merge_from(part, 0)
        expected += count
    base.ntotal = ivf.ntotal if ivf is not None else base.ntotal  # a wrapper (PCA, ...) counts its IVF's vectors
    return base


def empty_copy(index: faiss.Index) -> bytes:
    """The trained, empty index an index's vectors were added to (what :func:`train` made: its quantiser,
    search parameters back at their defaults), serialised: new shards are filled from it."""
    copy = from_bytes(to_bytes(index))
    copy.reset()
    ivf = faiss.try_extract_index_ivf(copy)
    if ivf is not None:
        ivf.nprobe = 1
    return to_bytes(copy)


def quantiser_digest(index: faiss.Index) -> str:
    """SHA-256 of :func:`empty_copy`: the same for the trained index and every index filled from it."""
    return digest(empty_copy(index))


def auto_factory(n: int) -> str:
    """``--factory auto`` for a sharded build: exact ``Flat`` below 100k references, else an IVF of about
    4 sqrt(n) lists (a power of two), Faiss's guideline for millions of vectors."""
    if n < AUTO_FLAT_LIMIT:
        return "Flat"
    return f"IVF{1 << int(round(np.log2(4 * np.sqrt(n))))},Flat"


def merge_results(parts: list[tuple[np.ndarray, np.ndarray]], k: int) -> tuple[np.ndarray, np.ndarray]:
    """The top-k of several shards' ``(distances, global ids)`` per query (Faiss's ``ResultHeap``), padded
    with id -1 and distance inf as a single index pads; ties go to the lower id."""
    nq = len(parts[0][0])
    heap = faiss.ResultHeap(nq, k)
    for d, i in parts:
        d = np.where(i < 0, np.inf, d).astype(np.float32)
        heap.add_result(np.ascontiguousarray(d), np.ascontiguousarray(i, dtype=np.int64))
    heap.finalize()
    dist, ids = heap.D.copy(), heap.I.copy()
    order = np.lexsort((np.where(ids < 0, np.iinfo(np.int64).max, ids), dist), axis=1)
    dist, ids = np.take_along_axis(dist, order, 1), np.take_along_axis(ids, order, 1)
    return np.where(ids < 0, np.inf, dist).astype(np.float32), ids


# --------------------------------------------------------------------------- shards that never pass the driver
#
# For a map larger than one process should hold: each shard's vectors are a *part* file (``.npy``) that the
# process filling it reads itself, in blocks, from a folder every worker reaches; the filled shard is written
# by that process beside its record (``NNN.faiss`` and ``NNN.json``), so what travels back is a few hundred
# bytes. A shard whose record and file agree is not filled again (a killed build resumes per shard). The shards
# are then served as they are (one actor each) or merged without loading them: Faiss's ``merge_ondisk`` maps
# each shard's inverted lists and writes one ``OnDiskInvertedLists`` file.

BLOCK = 32 << 20  # bytes of a part read, added and released at a time (65,536 rows of 128 floats)


def block_rows(dim: int) -> int:
    """Rows of ``dim`` float32 in one :data:`BLOCK` (a 2,736-float descriptor: 3,066 rows)."""
    return max(1, BLOCK // (4 * dim))


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def shard_record(out: Path) -> dict[str, Any] | None:
    """The record beside a filled shard file ``out`` (``NNN.json``), or None where the shard is missing,
    unfinished or does not match its record (then it is filled again)."""
    import json

    meta = out.with_suffix(".json")
    try:
        rec = json.loads(meta.read_text())
        ok = out.is_file() and file_digest(out) == rec.get("sha256")
    except (OSError, ValueError):
        return None
    return rec if ok else None


def fill_part(trained: bytes, part: str | Path | list[str] | list[Path], first_id: int, out: str | Path
              ) -> dict[str, Any]:
    """Fill one shard from a part file, or from several in order, and write it to ``out`` (atomically, then
    its record ``out`` with ``.json``): the parts' vectors (``[n, D]`` float32 ``.npy`` files, read by
    :class:`PartFile`) added to a copy of the trained index a :data:`BLOCK` at a time with ids ``first_id ...``.
    Returns the record (file name, first id, count, SHA-256, seconds). An IVF only: flat shards of a map this
    size are not an index."""
    import json
    import time

    from placerec.core.io import atomic_path, write_text

    t = time.perf_counter()
    out = Path(out)
    index = from_bytes(trained)
    if faiss.try_extract_index_ivf(index) is None:
        raise OptionError("a streamed build fills inverted lists: use an IVF factory (IVF<n>,PQ<m> or IVF<n>,Flat)")
    next_id = first_id
    for path in part if isinstance(part, list) else [part]:
        part_file = PartFile(path)
        if part_file.dim != index.d:
            raise PlacerecError(f"{path}: [{part_file.rows}, {part_file.dim}] vectors, expected [n, {index.d}]")
        step = block_rows(part_file.dim)
        for a in range(0, part_file.rows, step):
            block = part_file.read(a, min(part_file.rows, a + step))
            index.add_with_ids(block, np.arange(next_id, next_id + len(block), dtype=np.int64))
            next_id += len(block)
    with atomic_path(out) as tmp:
        faiss.write_index(index, str(tmp))
    rec = {"file": out.name, "first_id": int(first_id), "count": int(next_id - first_id),
           "sha256": file_digest(out), "fill_s": round(time.perf_counter() - t, 3)}
    write_text(out.with_suffix(".json"), json.dumps(rec))
    return rec


def flat_parts(parts: list[tuple[Any, int]]) -> list[tuple[Path, int]]:
    """``(path or [paths], rows)`` items as one ``(path, rows)`` per file, in order (each file's rows read
    from its header)."""
    out: list[tuple[Path, int]] = []
    for path, count in parts:
        if isinstance(path, list):
            out += [(Path(p), PartFile(p).rows) for p in path]
        else:
            out.append((Path(path), int(count)))
    return out


def rows_of_parts(parts: list[tuple[Any, int]], ids: np.ndarray) -> np.ndarray:
    """The vectors of global row ``ids`` (ascending) of the parts, each read on its own: without loading
    or mapping any part (a memory map's touched pages count in the reader's resident memory)."""
    out, start = [], 0
    for path, count in flat_parts(parts):
        sel = ids[(ids >= start) & (ids < start + count)] - start
        if len(sel):
            out.append(PartFile(path).rows_at(sel))
        start += count
    return np.ascontiguousarray(np.concatenate(out))


def sample_parts(parts: list[tuple[Any, int]], n: int, seed: int = 0) -> np.ndarray:
    """``n`` rows drawn at random from the part files (``(path, rows)``): the training sample of a streamed
    build (1 GB resident for a sample of 10M rows had the parts been memory-mapped)."""
    total = sum(c for _, c in flat_parts(parts))
    take = np.sort(np.random.default_rng(seed).choice(total, size=min(n, total), replace=False))
    return rows_of_parts(parts, take)


def exact_neighbours(parts: list[tuple[Any, int]], queries: np.ndarray, k: int) -> np.ndarray:
    """Ids of each query's ``k`` nearest rows of the parts by exact L2, read a :data:`BLOCK` at a time
    (memory: one block, whatever the map's size)."""
    best: list[tuple[np.ndarray, np.ndarray]] = []
    start = 0
    for path, count in flat_parts(parts):
        f = PartFile(path)
        step = block_rows(f.dim)
        for a in range(0, f.rows, step):
            block = f.read(a, min(f.rows, a + step))
            d, i = faiss.knn(queries, block, min(k, len(block)))
            best = [merge_results([*best, (d, np.where(i >= 0, i + start + a, -1))], k)]
        start += count
    return best[0][1] if best else np.full((len(queries), k), -1, np.int64)


class PartFile:
    """A part: an ``[n, D]`` float32 ``.npy`` read by plain reads (blocks or single rows), never mapped."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read(f)
                self.offset = f.tell()
        except (OSError, ValueError) as e:
            raise PlacerecError(f"{path}: not a vectors part (.npy of float32 rows): {e}") from None
        if len(shape) != 2 or fortran or dtype != np.float32:
            raise PlacerecError(f"{path}: {shape} {dtype} vectors, expected C-ordered float32 rows [n, D]")
        self.rows, self.dim = int(shape[0]), int(shape[1])

    def read(self, a: int, b: int) -> np.ndarray:
        with open(self.path, "rb") as f:
            f.seek(self.offset + 4 * self.dim * a)
            return np.fromfile(f, dtype=np.float32, count=(b - a) * self.dim).reshape(b - a, self.dim)

    def rows_at(self, rows: np.ndarray) -> np.ndarray:
        out = np.empty((len(rows), self.dim), np.float32)
        step = 4 * self.dim
        with open(self.path, "rb") as f:
            for j, r in enumerate(rows.tolist()):
                f.seek(self.offset + step * r)
                out[j] = np.frombuffer(f.read(step), dtype=np.float32)
        return out


def merge_on_disk(trained: bytes, shard_files: list[Path], index_path: Path) -> faiss.Index:
    """One index of the filled shards (in id order) whose inverted lists live in ``index_path`` with
    ``.ivfdata`` (Faiss's ``merge_ondisk``: the shards memory-mapped, never loaded), written to
    ``index_path``. Read it back with ``faiss.read_index(path, IO_FLAG_ONDISK_SAME_DIR | IO_FLAG_READ_ONLY)``
    (:data:`placerec.index.store.ONDISK_FLAGS`): its ``OnDiskInvertedLists`` map the ``.ivfdata`` file
    themselves, found beside ``path`` (a plain read opens the path recorded at writing: after a move, that
    folder's lists, or another index's) and read-only (else ``r+``); with ``IO_FLAG_MMAP`` as well, faiss 1.16.1
    crashes on the first search."""
    from faiss.contrib.ondisk import merge_ondisk

    index = from_bytes(trained)
    merge_ondisk(index, [str(f) for f in shard_files], str(index_path.with_suffix(".ivfdata")))
    faiss.write_index(index, str(index_path))
    return index


# --------------------------------------------------------------------------- what Ray runs in its workers
#
# Task bodies and the shard actor live here, in the index layer, so that a Ray worker running them imports
# Faiss and numpy only (placerec.inference.distributed brings torch: 2 s and some 300 MB a worker).


def peak_rss() -> int:
    """This process's peak resident memory in bytes (VmHWM), -1 where /proc does not say."""
    try:
        hwm = next(ln for ln in Path("/proc/self/status").read_text().splitlines() if ln.startswith("VmHWM:"))
        return int(hwm.split()[1]) * 1024
    except (OSError, StopIteration, ValueError):
        return -1


def fill_task(trained: bytes, vectors: np.ndarray, first_id: int) -> tuple[bytes, float, int]:
    """Ray task body: one shard (:func:`fill`), with its wall seconds and its worker's :func:`peak_rss`."""
    import time

    t = time.perf_counter()
    data = fill(trained, vectors, first_id)
    return data, time.perf_counter() - t, peak_rss()


def fill_part_task(trained: bytes, part: str | list[str], first_id: int, out: str) -> dict[str, Any]:
    """Ray task body: :func:`fill_part`, with its worker's :func:`peak_rss`."""
    rec = fill_part(trained, part, first_id, out)
    return {**rec, "peak_rss": peak_rss()}


class ShardActor:
    """Ray actor: one shard file of an index directory, searched with the index's search parameters."""

    def __init__(self, path: str, sha256: str, first_id: int, search_params: str) -> None:
        data = Path(path).read_bytes()
        if digest(data) != sha256:
            raise PlacerecError(f"{path}: damaged (its SHA-256 is not the one in meta.json); rebuild the index")
        self.index = faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))
        self.flat = faiss.try_extract_index_ivf(self.index) is None
        self.first_id = first_id
        if search_params:
            set_search_params(self.index, search_params)

    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        d, i = self.index.search(np.ascontiguousarray(q, np.float32), k)
        if self.flat:
            i = np.where(i >= 0, i + self.first_id, -1)
        return d, i.astype(np.int64)
