"""``--engine ray``: embedding on a Ray Data pipeline, the sharded index build, and shards served by actors.

Embedding (:func:`ray_batches`): the rows to embed become a Ray dataset; images are decoded and preprocessed
in tasks (the same :func:`~placerec.data.omni.load_and_preprocess` as the local path) and the network runs
in an actor pool (``map_batches`` with a callable class: one model load per actor, ``--batch`` images per
call, ``--gpus-per-worker`` each). Embeddings come back to this process, which writes them to the features
store or cache exactly as a local run does (:mod:`placerec.inference.embed`): appended shards keyed by
image content, so a killed job resumes from what it wrote and a retried Ray task never writes anything.

Index (:func:`build_shards`): the trained IVF (:mod:`placerec.index.sharded`) goes to the object store
once; each shard of the vectors is added to it in a Ray task with its global ids; the shards come back and
are merged into an ordinary index. :class:`ShardSearch` holds one shard per actor for ``serve --engine ray``
and merges their top-k.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.engine import Engine, cluster_workers, import_ray
from placerec.core.errors import PlacerecError
from placerec.data.omni import CameraGeometry, load_and_preprocess
from placerec.index import sharded
from placerec.index.store import ONDISK_FILE, ONDISK_KEY, PlaceIndex
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import LoadedModel

log = logging.getLogger(__name__)

PLACE_S = 120.0  # how long serve waits for its shard actors to start


def decode(batch: dict[str, np.ndarray], geometry: CameraGeometry, size: int, mean: Any, std: Any,
           photometric: str) -> dict[str, np.ndarray]:
    """Ray Data task: ``{"row", "path"}`` -> ``{"row", "image" [B, 3, S, S], "error"}`` (zeros where bad)."""
    images = np.zeros((len(batch["row"]), 3, size, size), np.float32)
    errors = []
    for j, path in enumerate(batch["path"].tolist()):
        try:
            images[j] = load_and_preprocess(Path(path), geometry, size, mean, std, photometric)
            errors.append("")
        except PlacerecError as e:
            errors.append(str(e) or "unreadable")
    return {"row": batch["row"], "image": images, "error": np.array(errors, dtype=object)}


def good_rows(errors: np.ndarray) -> np.ndarray:
    """The mask of a batch's rows that were embedded (no error message)."""
    return np.array([not e for e in errors.tolist()], dtype=bool)


def paths_digest(paths: Sequence[str]) -> str:
    import hashlib

    return hashlib.sha256("\n".join(paths).encode()).hexdigest()


def write_part(parts_dir: Path, rows: np.ndarray, paths: np.ndarray, vecs: np.ndarray, errors: np.ndarray) -> str:
    """One embedded batch as a part of a streamed build: ``part-<first row>.npy`` (the good rows' vectors, in
    row order), then its record ``.json`` (the rows, their paths' SHA-256, each bad row's error), each written
    atomically; a part whose record is there is whole. Returns the part's name."""
    import json

    from placerec.core.io import atomic_path, write_text

    order = np.argsort(rows, kind="stable")
    rows, paths, vecs, errors = rows[order], paths[order], vecs[order], errors[order]
    good = good_rows(errors)
    name = f"part-{int(rows[0]):09d}"
    with atomic_path(parts_dir / f"{name}.npy") as tmp:
        with open(tmp, "wb") as f:
            np.save(f, np.ascontiguousarray(vecs[good], np.float32))
    rec = {"rows": rows.tolist(), "good": good.tolist(), "errors": [str(e) for e in errors.tolist()],
           "paths_sha256": paths_digest([str(p) for p in paths.tolist()])}
    write_text(parts_dir / f"{name}.json", json.dumps(rec))
    return name


class EmbedActor:
    """Ray Data actor: the model, loaded once per actor; ``{"row", "path"}`` batches -> ``{"row", "vec",
    "error"}``. It decodes its own batches (:func:`decode`, on as many threads as it has CPUs: OpenCV
    releases the GIL), so what crosses the object store is paths and vectors, not decoded images (600 KB
    each at 224 px), and the network runs on the same CPUs between decodes."""

    def __init__(self, model_ref: tuple[Any], options: EmbedOptions, int8: bytes | None, rotations: int = 1,
                 view_geometry: CameraGeometry | None = None, decode_args: dict[str, Any] | None = None,
                 parts_dir: str | None = None, threads: int = 0) -> None:
        import os

        import ray
        import torch

        from placerec.core.cpus import cpu_count
        from placerec.inference.backends import prepare_model

        if threads:  # its CPUs, not the node's (set here, not by a runtime_env: that starts a worker of its own)
            os.environ["PLACEREC_THREADS"] = str(threads)
        torch.set_num_threads(cpu_count())  # the actor's CPUs ($PLACEREC_THREADS), as ONNX Runtime's sessions
        self.threads = cpu_count()
        self.decode_args = decode_args
        self.parts_dir = parts_dir
        self.model: LoadedModel = ray.get(model_ref[0])
        self.options = options
        self.rotations, self.view_geometry = rotations, view_geometry
        if int8 is not None:  # an index's int8 embedder: this process opens its own session
            from placerec.inference import quantize

            quantize.register(int8)
        if options.engine.gpus_per_worker and torch.cuda.is_available():
            self.model.embedder.to("cuda")
        prepare_model(self.model, options)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        import torch

        from placerec.inference.views import embed_views

        paths = batch.get("path")
        if "image" not in batch:  # paths: decoded here, split over the actor's CPUs
            batch = self._decode(batch)
        good = good_rows(batch["error"])
        vecs = np.zeros((len(good), self.rotations * self.model.embedder.dim), np.float32)
        if good.any():
            x = torch.from_numpy(np.ascontiguousarray(batch["image"][good]))
            vecs[good] = embed_views(self.run, x, self.rotations, self.view_geometry, self.options.batch_size)
        if self.parts_dir is not None:  # the vectors stay here, written as a part; rows and errors go back
            assert paths is not None
            name = write_part(Path(self.parts_dir), batch["row"], paths, vecs, batch["error"])
            return {"row": batch["row"], "error": batch["error"], "part": np.full(len(good), name)}
        return {"row": batch["row"], "vec": vecs, "error": batch["error"]}


    def _decode(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from concurrent.futures import ThreadPoolExecutor

        args = self.decode_args
        assert args is not None
        n = len(batch["row"])
        parts = np.array_split(np.arange(n), max(1, min(self.threads, n)))
        with ThreadPoolExecutor(len(parts)) as pool:
            outs = list(pool.map(lambda ix: decode({k: v[ix] for k, v in batch.items()}, **args),
                                 [p for p in parts if len(p)]))
        return {"row": np.concatenate([o["row"] for o in outs]), "image": np.concatenate([o["image"] for o in outs]),
                "error": np.concatenate([o["error"] for o in outs])}

    def run(self, x: Any) -> np.ndarray:
        import torch

        from placerec.inference.backends import run_model

        if next(self.model.embedder.parameters()).is_cuda:
            with torch.inference_mode():
                return self.model.embedder(x.to("cuda")).float().cpu().numpy()
        return run_model(self.model, x, self.options)


def quiet_data(ray: Any) -> None:
    """Ray Data without its own progress bars and banners (placerec draws one bar per run)."""
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    ctx.enable_auto_log_stats = False
    for name in ("ray.data", "ray"):  # its notes on settings we chose (progress bars off, ...) are not the user's
        logging.getLogger(name).setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", category=UserWarning, module=r"ray\.data")  # "fewer blocks than actors"


def ray_batches(model: LoadedModel, files: Sequence[Path], geometry: CameraGeometry, options: EmbedOptions,
                rotations: int = 1, view_geometry: CameraGeometry | None = None
                ) -> Iterator[tuple[np.ndarray, np.ndarray, list[tuple[int, str]]]]:
    """Embed ``files`` on Ray: yields ``(positions into files, vectors [b, D], [(position, error)])`` as
    batches finish (in any order); with ``rotations`` R > 1 each vector is the R yaw views' side by side
    (:func:`~placerec.inference.views.embed_views`)."""
    items = [{"row": i, "path": str(f)} for i, f in enumerate(files)]
    for batch in _embedded(model, items, geometry, options, rotations, view_geometry):
        rows = np.asarray(batch["row"], dtype=np.int64)
        errs = [(int(r), str(e)) for r, e in zip(rows.tolist(), batch["error"].tolist()) if e]
        good = good_rows(batch["error"])
        yield rows[good], np.asarray(batch["vec"], np.float32)[good], errs


def _embedded(model: LoadedModel, items: list[dict[str, Any]], geometry: CameraGeometry, options: EmbedOptions,
              rotations: int = 1, view_geometry: CameraGeometry | None = None, parts_dir: Path | None = None
              ) -> Iterator[dict[str, np.ndarray]]:
    """The Ray Data pipeline of ``items`` (``{"row", "path"}``): batches of ``{"row", "vec", "error"}`` as they
    finish, or with ``parts_dir`` ``{"row", "error", "part"}`` (the vectors written there by the actors)."""
    ray = import_ray()
    quiet_data(ray)
    workers = cluster_workers(options.engine, ray)
    cpus = int(ray.cluster_resources().get("CPU", 1))
    if workers > cpus:  # an actor pool larger than the cluster would wait for CPUs forever
        log.warning("--workers %d: the Ray cluster has %d CPU(s); running %d model actor(s)", workers, cpus,
                    max(1, cpus))
        workers = max(1, cpus)
    cfg = model.config
    # one block per batch: each comes back (and reaches the store) as soon as it is embedded, so a killed job
    # loses at most the batches in flight
    ds = ray.data.from_items(items, override_num_blocks=max(1, -(-len(items) // options.batch_size)))
    decode_args = {"geometry": geometry, "size": cfg.input_size, "mean": cfg.mean, "std": cfg.std,
                   "photometric": cfg.photometric}
    # each actor takes an equal share of the cluster's CPUs and decodes its own batches on them: on one
    # 2-core box one actor of 2 threads (the local path's), not 2 actors of 1 behind decode tasks of none
    node_cpus = [int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive")]
    threads = max(1, min(cpus // workers, max(node_cpus, default=1)))  # an actor fits on one node
    model_ref = ray.put(model)
    int8 = None
    if options.backend == "onnx-int8":
        from placerec.inference import quantize

        int8 = quantize.registered_bytes(options.int8)
    ds = ds.map_batches(EmbedActor, fn_constructor_args=((model_ref,), options, int8, rotations, view_geometry,
                                                         decode_args, str(parts_dir) if parts_dir else None, threads),
                        batch_size=options.batch_size, batch_format="numpy",
                        compute=ray.data.ActorPoolStrategy(size=workers), num_cpus=threads,
                        num_gpus=options.engine.gpus_per_worker or None)
    log.info("ray: embedding %d image(s) on %d actor(s) of %d CPU(s)", len(items), workers, threads)
    yield from ds.iter_batches(batch_size=None, batch_format="numpy", prefetch_batches=2)


def ray_outputs(model: LoadedModel, files: Sequence[Path], geometry: CameraGeometry, options: EmbedOptions,
                rotations: int, view_geometry: CameraGeometry | None, desc: str,
                where: Callable[[int], str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(outputs [Q, R * D], ok [Q])`` of query files embedded at ``rotations`` yaw views on Ray, nothing
    cached (as :func:`~placerec.inference.localizer.outputs_of_files` does in this process)."""
    from placerec.core import progress
    from placerec.core.engine import ray_session

    out = np.zeros((len(files), rotations * model.embedder.dim), np.float32)
    ok = np.zeros(len(files), dtype=bool)
    with ray_session(options.engine):
        batches = ray_batches(model, files, geometry, options, rotations, view_geometry)
        for rows, vecs, errors in progress.track(batches, total=-(-len(files) // options.batch_size), desc=desc):
            for j, msg in errors:
                name = where(j) if where else str(files[j])
                if not options.skip_bad:
                    raise PlacerecError(f"{name}: {msg.split(': ', 1)[-1]}")
                log.warning("%s: %s (skipped)", name, msg.split(": ", 1)[-1])
            out[rows], ok[rows] = vecs, True
    return out, ok


# --------------------------------------------------------------------------- the sharded index


def build_shards(factory: str, vectors: np.ndarray, engine: Engine) -> dict[str, Any]:
    """Train ``factory`` on a sample, add the vectors shard by shard in Ray tasks (one per worker), return
    ``{"index": merged faiss index, "trained": bytes, "shards": [(first_id, bytes)], "timings": {...}}``."""
    ray = import_ray()
    n = len(vectors)
    count = max(1, min(cluster_workers(engine, ray), n))
    t0 = time.perf_counter()
    trained = sharded.to_bytes(sharded.train(factory, vectors))
    t_train = time.perf_counter() - t0
    bounds = np.linspace(0, n, count + 1).astype(int)
    trained_ref = ray.put(trained)
    task = ray.remote(num_cpus=1)(sharded.fill_task)
    refs = [task.remote(trained_ref, vectors[a:b], int(a)) for a, b in zip(bounds[:-1], bounds[1:])]
    done = ray.get(refs)
    t1 = time.perf_counter()
    parts = [(int(a), d[0]) for a, d in zip(bounds[:-1], done)]
    merged = sharded.merge(trained, parts)
    t_merge = time.perf_counter() - t1
    log.info("ray: %d vector(s) in %d shard(s): train %.1f s, add %.1f s, merge %.1f s", n, count, t_train,
             t1 - t0 - t_train, t_merge)
    return {"index": merged, "trained": trained, "shards": parts,
            "timings": {"train_s": t_train, "add_s": t1 - t0 - t_train, "merge_s": t_merge,
                        "shard_peak_rss": [int(d[2]) for d in done]}}


STREAM_PER_LIST = 64  # training rows per inverted list of a streamed build (Faiss asks for 39 at least)


def stream_shards(factory: str, parts: list[tuple[Any, int]], out_dir: str | Path, engine: Engine,
                  seed: int = 0) -> dict[str, Any]:
    """Build the shards of an IVF index whose vectors never pass through this process: ``parts`` are
    ``(.npy file or [files], rows)`` in id order, one per shard, in a folder every worker reaches; one Ray
    task per shard reads its files, fills its shard and writes it as ``out_dir/shards/NNN.faiss`` with its record
    (:func:`placerec.index.sharded.fill_part`). The quantiser is trained here once on
    :data:`STREAM_PER_LIST` rows per list drawn from the parts (:func:`~placerec.index.sharded.sample_parts`)
    and kept as ``out_dir/trained.faiss``, so a build killed part-way resumes: shards whose file matches its
    record are kept, the rest filled again from the same quantiser. Returns ``{"trained": bytes,
    "records": [...] in id order, "kept": shards reused, "timings": {...}}``."""
    from placerec.core import progress
    from placerec.core.io import atomic_path

    ray = import_ray()
    out_dir = Path(out_dir)
    shard_dir = out_dir / sharded.SHARD_DIR
    shard_dir.mkdir(parents=True, exist_ok=True)
    trained_file = out_dir / "trained.faiss"
    t0 = time.perf_counter()
    if trained_file.is_file():
        trained = trained_file.read_bytes()
    else:
        import faiss

        dim = sharded.PartFile(sharded.flat_parts(parts)[0][0]).dim
        ivf = faiss.try_extract_index_ivf(sharded.make_faiss(factory, dim))
        if ivf is None:
            raise PlacerecError(f"--factory {factory}: a streamed build fills inverted lists; use IVF<n>,PQ<m> or "
                                "IVF<n>,Flat")
        sample = sharded.sample_parts(parts, STREAM_PER_LIST * int(ivf.nlist), seed)
        trained = sharded.to_bytes(sharded.train(factory, sample, seed))
        del sample
        with atomic_path(trained_file) as tmp:
            tmp.write_bytes(trained)
    t_train = time.perf_counter() - t0
    records: dict[int, dict[str, Any]] = {}
    pending = []
    first = 0
    for i, (path, count) in enumerate(parts):
        out = shard_dir / f"{i:03d}.faiss"
        rec = sharded.shard_record(out)
        if rec is not None and rec.get("first_id") == first and rec.get("count") == count:
            records[i] = rec
        else:
            pending.append((i, [str(p) for p in path] if isinstance(path, list) else str(path), first, str(out)))
        first += int(count)
    kept = len(records)
    task = ray.remote(num_cpus=1)(sharded.fill_part_task)
    ref = ray.put(trained)
    futures = {task.remote(ref, path, first_id, out): i for i, path, first_id, out in pending}
    t1 = time.perf_counter()
    waiting = list(futures)
    for _ in progress.track(range(len(waiting)), total=len(waiting), desc="filling shards"):
        done, waiting = ray.wait(waiting, num_returns=1)
        records[futures[done[0]]] = ray.get(done[0])
    t_fill = time.perf_counter() - t1
    log.info("ray: %d shard(s) filled, %d kept from an earlier run: train %.1f s, fill %.1f s", len(pending), kept,
             t_train, t_fill)
    recs = [records[i] for i in range(len(parts))]
    for r in recs:
        r["file"] = f"{sharded.SHARD_DIR}/{Path(r['file']).name}"
    return {"trained": trained, "records": recs, "kept": kept,
            "timings": {"train_s": t_train, "fill_s": t_fill,
                        "shard_peak_rss": [int(r.get("peak_rss", -1)) for r in recs]}}


def embed_to_parts(model: LoadedModel, files: Sequence[Path], geometry: CameraGeometry, options: EmbedOptions,
                   parts_dir: Path, where: Callable[[int], str] | None = None
                   ) -> tuple[list[tuple[Path, int]], np.ndarray]:
    """Embed ``files`` on Ray with every batch's vectors written by the actor that embedded it
    (:func:`write_part`) into ``parts_dir`` (a folder every node reaches): what comes back here is rows and
    errors. Parts already there whose record matches their rows' paths are kept (a killed build run again
    embeds only what is missing). Returns ``(parts [(file, vectors)] in id order, the file positions of the
    ids in order)``."""
    import json

    from placerec.core import progress
    from placerec.core.engine import ray_session

    parts_dir.mkdir(parents=True, exist_ok=True)
    names = [str(f) for f in files]
    done: dict[str, dict[str, Any]] = {}
    for rec_file in sorted(parts_dir.glob("part-*.json")):
        try:
            rec = json.loads(rec_file.read_text())
            rows = [int(r) for r in rec["rows"]]
            ok = (all(0 <= r < len(names) for r in rows)
                  and rec.get("paths_sha256") == paths_digest([names[r] for r in rows])
                  and sharded.PartFile(rec_file.with_suffix(".npy")).rows == sum(rec["good"]))
        except (OSError, ValueError, KeyError, TypeError, PlacerecError):
            ok = False
        if ok:
            done[rec_file.stem] = rec
        else:  # another manifest's, or cut off: embedded again
            rec_file.unlink(missing_ok=True)
            rec_file.with_suffix(".npy").unlink(missing_ok=True)
    covered = {r for rec in done.values() for r in rec["rows"]}
    items = [{"row": i, "path": n} for i, n in enumerate(names) if i not in covered]
    if done:
        bad = sum(not g for rec in done.values() for g in rec["good"])
        log.info("ray: %d image(s) kept from %d part(s) of an earlier run in %s%s", len(covered) - bad, len(done),
                 parts_dir, f" ({bad} unreadable)" if bad else "")
    if items:
        with ray_session(options.engine):
            batches = _embedded(model, items, geometry, options, parts_dir=parts_dir)
            for batch in progress.track(batches, total=-(-len(items) // options.batch_size),
                                        desc="embedding references"):
                for part in sorted(set(batch["part"].tolist())):
                    done[part] = json.loads((parts_dir / f"{part}.json").read_text())
    parts, order = [], []
    for name in sorted(done, key=lambda n: min(done[n]["rows"])):
        rec = done[name]
        for r, e in zip(rec["rows"], rec["errors"]):
            if e:
                what = where(r) if where else names[r]
                if not options.skip_bad:
                    raise PlacerecError(f"{what}: {e.split(': ', 1)[-1]}")
                log.warning("%s: %s (skipped)", what, e.split(": ", 1)[-1])
        good = [r for r, g in zip(rec["rows"], rec["good"]) if g]
        parts.append((parts_dir / f"{name}.npy", len(good)))
        order += good
    return parts, np.asarray(order, dtype=np.int64)


def streamed_index(model: LoadedModel, files: Sequence[Path], geometry: CameraGeometry, options: EmbedOptions,
                   factory: str, staging: Path, references: Callable[[np.ndarray], list[dict[str, str]]],
                   columns: list[str], meta: dict[str, Any], search_params: str | None,
                   where: Callable[[int], str] | None = None) -> PlaceIndex:
    """``index build --engine ray`` with an IVF: an index whose vectors never pass through this process.
    The actors write the vectors (:func:`embed_to_parts`, into ``staging/parts``); the quantiser is trained
    here on a sample of them; one Ray task per shard (``--workers``) fills its shard from its parts and
    writes it (:func:`stream_shards`); the shards are merged into on-disk inverted lists
    (:func:`~placerec.index.sharded.merge_on_disk`, ``index.ivfdata``) and the search parameter is tuned
    against exact search streamed over the parts. ``staging`` (beside the index) keeps every step, so a
    killed build resumes; the caller saves the index, then removes it. ``references(ids)``: the reference
    rows of those file positions, in that order."""
    from placerec.core.engine import ray_session
    from placerec.index.store import silenced

    stamp = {"model": (meta.get("model") or {}).get("digest"), "geometry": meta.get("geometry"),
             "backend": options.backend, "bf16": options.bf16}
    _staging(staging, stamp, factory)
    parts, ids = embed_to_parts(model, files, geometry, options, staging / "parts", where)
    if not len(ids):
        raise PlacerecError("no image could be embedded; check the files")
    with ray_session(options.engine) as ray:
        count = max(1, min(cluster_workers(options.engine, ray), len(ids)))
        groups = _groups(parts, count)
        res = stream_shards(factory, groups, staging, options.engine)
    shard_files = [staging / r["file"] for r in res["records"]]
    (staging / "merged").mkdir(exist_ok=True)
    for old in (staging / "merged").iterdir():  # an earlier try's
        old.unlink()
    with silenced(1):  # Faiss prints the size it gives the lists' file
        merged = sharded.merge_on_disk(res["trained"], shard_files, staging / "merged" / "index.faiss")
    truth = _exact_truth(parts, len(ids))
    meta = {**meta, ONDISK_KEY: ONDISK_FILE}
    index = PlaceIndex.assemble(merged, None, references(ids), columns, factory, meta, search_params, truth=truth)
    records = []
    for r in res["records"]:
        index.shard_files[r["file"]] = staging / r["file"]
        records.append({k2: r[k2] for k2 in ("file", "first_id", "count", "sha256")})
    quantiser = sharded.quantiser_digest(sharded.from_bytes(res["trained"]))
    index.meta["engine"] = options.engine.record(workers=len(records), shards=records, quantiser_sha256=quantiser,
                                                 timings={k2: v for k2, v in res["timings"].items()
                                                          if k2 != "shard_peak_rss"})
    return index


def _staging(staging: Path, stamp: dict[str, Any], factory: str) -> None:
    """The folder of a streamed build's work, kept from an earlier run where it was made for the same vectors
    (``stamp``: model, geometry, backend), its shards too where also for the same ``factory``."""
    import json
    import shutil

    from placerec.core.io import write_text

    staging.mkdir(parents=True, exist_ok=True)
    stamp_file = staging / "build.json"
    try:
        before = json.loads(stamp_file.read_text()) if stamp_file.is_file() else None
    except (OSError, ValueError):
        before = {}
    if before is not None and {k: v for k, v in before.items() if k != "factory"} != stamp:
        changed = ", ".join(k for k in stamp if (before or {}).get(k) != stamp[k]) or "its record"
        log.info("%s: an earlier build's vectors for another %s: embedded again", staging, changed)
        shutil.rmtree(staging)
        staging.mkdir(parents=True)
    elif before is not None and before.get("factory") != factory:  # its vectors kept, its shards not
        if (staging / "trained.faiss").is_file():
            log.info("%s: an earlier build's shards for --factory %s: filled again for %s", staging,
                     before.get("factory"), factory)
        for name in ("shards", "merged", "trained.faiss"):
            target = staging / name
            if target.is_dir():
                shutil.rmtree(target)
            else:
                target.unlink(missing_ok=True)
    write_text(stamp_file, json.dumps({**stamp, "factory": factory}))


def _exact_truth(parts: list[tuple[Path, int]], n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(queries, exact ids)`` for :func:`~placerec.index.store.autotune` from a map's parts: stored rows as
    the queries (as :func:`~placerec.index.store.recall_against_exact` draws them), each one's own id, then
    its exact neighbours but itself, streamed over the parts."""
    from placerec.index.store import TUNE_QUERIES, drop_self

    k = min(10, n - 1)
    qid = np.sort(np.random.default_rng(0).choice(n, size=min(TUNE_QUERIES, n), replace=False))
    q = sharded.rows_of_parts(parts, qid)
    ref = np.zeros((len(q), k + 1), np.int64)
    ref[:, 0] = qid
    if k >= 1:
        ref[:, 1:] = drop_self(sharded.exact_neighbours(parts, q, k + 1), qid, k)
    return q, ref


def _groups(parts: list[tuple[Path, int]], count: int) -> list[tuple[list[Path], int]]:
    """The parts (in id order) as at most ``count`` runs of about equal rows: one shard each."""
    total = sum(n for _, n in parts)
    out: list[tuple[list[Path], int]] = []
    files: list[Path] = []
    rows = seen = 0
    for path, n in parts:
        files.append(path)
        rows += n
        seen += n
        if seen >= total * (len(out) + 1) / count and len(out) < count - 1:
            out.append((files, rows))
            files, rows = [], 0
    if files:
        out.append((files, rows))
    return out


def sharded_index(emb: np.ndarray, references: list[dict[str, str]], columns: list[str], factory: str,
                  meta: dict[str, Any], search_params: str | None, engine: Engine) -> PlaceIndex:
    """An index built in shards on Ray (:func:`build_shards`), its shards kept in the directory and listed in
    ``meta.json``'s ``engine`` with the trained quantiser's SHA-256."""
    if factory == "auto":
        factory = sharded.auto_factory(len(emb))
    sharded.kind(factory)
    out = build_shards(factory, emb, engine)
    index = PlaceIndex.assemble(out["index"], emb, references, columns, factory, meta, search_params)
    ends = [first for first, _ in out["shards"][1:]] + [len(emb)]
    records = []
    for i, ((first, data), end) in enumerate(zip(out["shards"], ends)):
        name = f"{sharded.SHARD_DIR}/{i:03d}.faiss"
        index.shard_files[name] = data
        records.append({"file": name, "first_id": first, "count": end - first, "sha256": sharded.digest(data)})
    index.meta["engine"] = engine.record(workers=len(records), shards=records,
                                         quantiser_sha256=sharded.quantiser_digest(out["index"]),
                                         timings={k: v for k, v in out["timings"].items() if k != "shard_peak_rss"})
    return index


def add_shard(index: PlaceIndex, vectors: np.ndarray, first_id: int) -> None:
    """After ``index add`` onto an index built in shards: its new references (``vectors``, ids ``first_id``
    on) become one more shard, filled from the index's own trained quantiser (checked against the SHA-256
    that ``meta.json`` recorded when the shards were built)."""
    eng = index.meta.get("engine") or {}
    records = sharded.shard_records(index.meta)
    trained = sharded.empty_copy(index.faiss_index())
    if sharded.digest(trained) != eng.get("quantiser_sha256"):  # a hand-edited meta.json or index.faiss
        raise PlacerecError("the index's quantiser is not the one its shards were filled from (meta.json "
                            "engine.quantiser_sha256); rebuild it with placerec index build --engine ray")
    data = sharded.fill(trained, vectors, first_id)
    name = f"{sharded.SHARD_DIR}/{len(records):03d}.faiss"
    index.shard_files[name] = data
    records.append({"file": name, "first_id": first_id, "count": len(vectors), "sha256": sharded.digest(data)})
    index.meta["engine"] = {**eng, "shards": records}


class ShardSearch:
    """The shards of an index directory, one per Ray actor; :meth:`search` merges their top-k."""

    def __init__(self, directory: str | Path, meta: dict[str, Any], engine: Engine,
                 search_params: str | None = None) -> None:
        ray = import_ray()
        records = sharded.shard_records(meta)
        if not records:
            raise PlacerecError(f"{directory}: built in one process, it has no shards to serve; rebuild it with "
                                "placerec index build --engine ray, or serve it with --engine local")
        params = search_params or str((meta.get("search") or {}).get("search_params") or "")
        # placed by memory (each actor holds its shard: its file size and room to search), not by CPU: a
        # search is short, and requests come one at a time
        self.actors = []
        for r in records:
            path = Path(directory) / r["file"]
            need = int(1.5 * path.stat().st_size) + (64 << 20) if path.is_file() else 64 << 20
            actor = ray.remote(num_cpus=0, memory=need)(sharded.ShardActor)
            self.actors.append(actor.remote(str(path), r["sha256"], int(r["first_id"]), params))
        probe = np.zeros((1, int(meta["dimension"])), np.float32)
        try:  # every shard loaded (and its SHA-256 checked) before the first request
            ray.get([a.search.remote(probe, 1) for a in self.actors], timeout=PLACE_S)
        except ray.exceptions.GetTimeoutError:
            raise PlacerecError(f"{directory}: its {len(records)} shard(s) could not all be placed on the Ray cluster "
                                f"within {PLACE_S:.0f} s (too little memory free?); add nodes, or serve it with "
                                "--engine local") from None
        except Exception as e:  # an actor that could not load its shard: say which and why, on one line
            lines = [ln.strip() for ln in str(e).splitlines() if "PlacerecError" in ln or "Error:" in ln]
            why = (lines[-1] if lines else type(e).__name__).split("PlacerecError: ")[-1][:300]
            raise PlacerecError(f"{directory}: a shard could not be loaded in its Ray actor ({why})") from None
        self.ray = ray

    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q_ref = self.ray.put(np.ascontiguousarray(q, np.float32))
        parts = self.ray.get([a.search.remote(q_ref, k) for a in self.actors])
        return sharded.merge_results(parts, k)
