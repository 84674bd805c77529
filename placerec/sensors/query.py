"""Answers from sensor readings: a sensor model's, or an index of sensor embeddings' (``placerec index
build --model SENSOR.pt``, ``placerec query``, ``placerec evaluate`` on UWB, 60 GHz, LiDAR and fused
models; :mod:`placerec.sensors.training` trains them).

A query is a manifest row of readings, not an image: ``query`` and ``evaluate`` take a manifest
(:mod:`placerec.sensors.data` names its columns). Every answer says which sensors it used; ``--sensors``
restricts them (the rest count as missing), and a row with none of the model's readings gets no answer
("unknown place").

An index of sensor embeddings is an ordinary placerec index directory (Faiss L2, the references
table, ``meta.json``) whose ``meta.json`` has a ``sensor_model`` field instead of the image
embedder's ``model`` and ``geometry``; the ``--task embed`` sensor model itself travels inside it as
the attachment :data:`SENSOR_MODEL_FILE` (SHA-256 checked on load), so a later ``query``, ``evaluate``
or ``index add`` needs nothing else.
"""

from __future__ import annotations

import hashlib
import logging
import time
from abc import abstractmethod
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import HELD_OUT, IMAGE_EXTENSIONS, Manifest, place_labels, sample_folders
from placerec.evaluation.evaluate import Positives, check_counts, finish, score, warn_if_queries_are_references
from placerec.evaluation.report import Scored, claim_report
from placerec.index.store import PlaceIndex, is_sensor_index, recorded_label
from placerec.inference.localizer import Candidates, Localizer, QueryResult, as_paths
from placerec.inference.vote import Answer, check_vote_options, vote
from placerec.sensors.data import SensorData
from placerec.sensors.training import SensorModel, read_rows

log = logging.getLogger(__name__)

SENSOR_MODEL_FILE = "sensor_model.pt"


@dataclass
class Ranked:
    """Answers of ``N`` rows with their ``K`` best candidates each (padding: id -1, label "").

    ``ids``: reference ids (index) or class indices (classifier); ``scores``: squared L2 distances
    (index) or probabilities (classifier); ``used``: the sensors each answer used ("" for none)."""

    ids: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    xy: np.ndarray
    answers: list[Answer]
    used: np.ndarray


def _parse_use(model: SensorModel, use: tuple[str, ...] | None, where: str) -> tuple[str, ...]:
    if use is None:
        return model.spec.sensors
    bad = [s for s in use if s not in model.spec.sensors]
    if bad:
        raise OptionError(f"--sensors {','.join(use)}: {where} has no {', '.join(bad)} (it has "
                          f"{', '.join(model.spec.sensors)})")
    return use


class SensorLocalizer(Localizer):
    """What a sensor model and a sensor index share: the model, its sensors, and the
    :class:`~placerec.inference.localizer.Localizer` interface over manifest rows of readings.

    ``use``: the sensors the answers may use (default all the model's; the others count as missing).
    """

    model: SensorModel
    source: str
    inputs = "readings"
    use: tuple[str, ...] | None = None
    skip_bad: bool = False  # a bad reading of a timed row counts as missing, as in the scored pass (--skip-bad)
    _kept: tuple[Manifest, SensorData] | None = None  # readings already read for this manifest

    @property
    def sensors(self) -> tuple[str, ...]:
        return self.model.spec.sensors

    def read(self, manifest: Manifest, skip_bad: bool = False, use: tuple[str, ...] | None = None,
             cache: bool = True) -> SensorData:
        """The readings of ``use`` (default all the model's sensors) for every row (see
        :meth:`SensorModel.read`)."""
        return self.model.read(manifest, skip_bad, _parse_use(self.model, use, self.source), cache)

    @abstractmethod
    def answer(self, data: SensorData, use: tuple[str, ...] | None = None, n: int | None = None) -> Ranked:
        """The ranked candidates and answers of every row of ``data``."""

    @abstractmethod
    def candidates(self, ranked: Ranked, i: int) -> list[dict[str, Any]]:
        """Row ``i``'s first ``k`` candidates as JSON-ready dicts."""

    def results(self, ranked: Ranked, names: list[str], extra: dict[str, Any] | None = None) -> list[QueryResult]:
        return [QueryResult(name, ranked.answers[i], ranked.ids[i], ranked.scores[i], ranked.labels[i],
                            ranked.xy[i], self.candidates(ranked, i), key=self.result_key,
                            extra={**(extra or {}), "used": ranked.used[i].split("+") if ranked.used[i] else []})
                for i, name in enumerate(names)]

    def read_manifest(self, path: str | Path, skip_bad: bool = False) -> Manifest:
        """A manifest of readings of this model's sensors (those in :attr:`use`)."""
        return read_rows(path, self.use or self.sensors, skip_bad)

    def query(self, paths: str | Path | list[str | Path], n: int | None = None,
              skip_bad: bool = False) -> list[QueryResult]:
        """Every row of each manifest file in ``paths``, answered."""
        out = []
        for m in as_paths(paths):
            if Path(m).suffix.lower() in IMAGE_EXTENSIONS:
                raise OptionError(f"{m}: {self.source} answers sensor readings, not images: pass a manifest CSV with "
                                  "its sensors' columns (uwb, mmwave, lidar; path = the camera image where it has one)")
            man = self.read_manifest(m, skip_bad)
            r = self.answer(self.read(man, skip_bad, self.use, cache=False), self.use, n)
            names = [str(row.get("path", i)) for i, row in enumerate(man.rows)]
            out += self.results(r, names, {"manifest": str(m)})
        return out

    def locate(self, manifest: Manifest, n: int | None = None, skip_bad: bool = False,
               use_cache: bool = False) -> tuple[list[QueryResult], np.ndarray]:
        """Every row is answered: a row with none of the sensors in use gets "unknown place"."""
        kept = self._kept
        data = kept[1] if kept is not None and kept[0] is manifest else self.read(manifest, skip_bad, self.use,
                                                                                 cache=use_cache)
        r = self.answer(data, self.use, n)
        return self.results(r, [str(f) for f in manifest.files]), np.ones(len(manifest), bool)

    def locate_timed(self, manifest: Manifest, i: int) -> QueryResult:
        """Row ``i``: reading its files (``load``) and answering it (``embed``: the encoders, with the
        search and the vote of an index)."""
        one = manifest.subset(np.array([i]))
        t0 = time.perf_counter()
        data = self.read(one, self.skip_bad, self.use, cache=False)
        t1 = time.perf_counter()
        r = self.answer(data, self.use)
        t2 = time.perf_counter()
        res = self.results(r, [str(one.files[0])])[0]
        res.timings = {"load": t1 - t0, "embed": t2 - t1}
        return res


class SensorAnswerer(SensorLocalizer):
    """A trained ``classify``/``regress`` sensor model answering for manifest rows (top-``n`` classes
    as the candidates of a classifier)."""

    def __init__(self, path: str | Path, k: int = 5) -> None:
        self.model = SensorModel(path)
        self.source = str(path)
        if self.model.spec.task == "embed":
            raise PlacerecError(f"{path}: an embed model answers through an index of its embeddings: placerec index "
                                f"build MANIFEST --model {path} --out INDEX, then query or evaluate INDEX")
        self.mode = "classify" if self.model.spec.task == "classify" else "regress"
        self.k = k
        self.label_kind = self.model.spec.label
        self.result_key = "candidates"

    def place_labels(self, kind: str) -> np.ndarray:
        if self.mode == "regress":
            return np.array([], object)
        if kind != self.label_kind:
            raise OptionError(f"{self.source} names {self.label_kind}s; score it with --positives {self.label_kind} "
                              "or radius:R")
        return np.array(self.model.head["classes"], object)

    @property
    def place_xy(self) -> np.ndarray:
        if self.mode == "regress":
            return np.zeros((0, 2))
        return np.array(self.model.head["class_xy"], np.float64)

    def answer(self, data: SensorData, use: tuple[str, ...] | None = None, n: int | None = None) -> Ranked:
        use = _parse_use(self.model, use, self.source)
        p = self.model.predict(data, use)
        rows = len(data)
        if self.mode == "regress":
            answers = [Answer(None, float(x), float(y), float("nan"), not u)
                       for x, y, u in zip(p["x"], p["y"], p["used"])]
            return Ranked(np.zeros((rows, 0), np.int64), np.zeros((rows, 0)), np.zeros((rows, 0), object),
                          np.zeros((rows, 0, 2)), answers, p["used"])
        prob = np.exp(p["log_prob"])
        n = min(max(n or self.k, self.k), prob.shape[1])
        top = np.argsort(-prob, axis=1, kind="stable")[:, :n]
        classes = np.array(self.model.head["classes"], object)
        cxy = self.place_xy
        answers = []
        for i in range(rows):
            if not p["used"][i]:
                answers.append(Answer(None, float("nan"), float("nan"), 0.0, True))
                continue
            answers.append(Answer(str(p["label"][i]), float(p["x"][i]), float(p["y"][i]), float(p["confidence"][i]),
                                  False))
        none = p["used"] == ""
        ids = np.where(none[:, None], -1, top)
        return Ranked(ids, np.take_along_axis(prob, top, 1), np.where(ids >= 0, classes[top], ""),
                      np.where(ids[..., None] >= 0, cxy[top], np.nan), answers, p["used"])


    def candidates(self, ranked: Ranked, i: int) -> list[dict[str, Any]]:
        return [{"rank": j + 1, "label": str(ranked.labels[i, j]), "probability": float(ranked.scores[i, j]),
                 "x": _num(ranked.xy[i, j, 0]), "y": _num(ranked.xy[i, j, 1])}
                for j in range(min(self.k, ranked.ids.shape[1])) if ranked.ids[i, j] >= 0]


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


class SensorIndex(SensorLocalizer):
    """An index of sensor embeddings with its embedder: embed the rows, k-NN search, vote."""

    mode = "retrieval"

    def __init__(self, index_dir: str | Path, k: int = 5, weighting: str = "inverse",
                 threshold: float | None = None, search_params: str | None = None) -> None:
        from placerec.index.store import set_search_params

        check_vote_options(k, threshold)
        self.source = str(index_dir)
        self.index = PlaceIndex.load(index_dir)
        self.model = sensor_model_of(self.index, self.source)
        if len(self.index) == 0:
            raise PlacerecError(f"{index_dir}: the index holds no references; add some with placerec index add")
        if search_params:
            set_search_params(self.index.index, search_params)
        self.k, self.weighting, self.threshold = k, weighting, threshold
        self.label_kind = recorded_label(self.index.meta, index_dir)
        self.labels = place_labels(self.index.references, self.index.columns, self.label_kind, self.source)
        self._xy = self.index.xy()

    def place_labels(self, kind: str) -> np.ndarray:
        if kind == self.label_kind:
            return self.labels
        return place_labels(self.index.references, self.index.columns, kind, self.source)

    @property
    def place_xy(self) -> np.ndarray:
        return self._xy

    def answer(self, data: SensorData, use: tuple[str, ...] | None = None, n: int | None = None) -> Ranked:
        use = _parse_use(self.model, use, self.source)
        p = self.model.predict(data, use)
        rows = len(data)
        n = max(n or self.k, self.k)
        have = np.flatnonzero(p["used"] != "")
        ids = np.full((rows, n), -1, np.int64)
        dist = np.full((rows, n), np.nan, np.float32)
        if len(have):
            d, i = self.index.search(np.ascontiguousarray(p["embedding"][have], np.float32), n)
            ids[have, : i.shape[1]], dist[have, : d.shape[1]] = i, d
        answers = [vote(ids[r, : self.k], dist[r, : self.k], self.labels, self._xy, self.weighting, self.threshold)
                   for r in range(rows)]
        c = Candidates.of_references(ids, dist, self.labels, self._xy)
        return Ranked(c.ids, c.scores, c.labels, c.xy, answers, p["used"])

    def candidates(self, ranked: Ranked, i: int) -> list[dict[str, Any]]:
        out = []
        for rank, (j, d) in enumerate(zip(ranked.ids[i, : self.k], ranked.scores[i, : self.k])):
            if j < 0:
                continue
            r = self.index.references[int(j)]
            x, y = self._xy[int(j)]
            out.append({"rank": rank + 1, "id": int(j), "path": r.get("path"),
                        "distance": float(np.sqrt(np.maximum(d, 0.0))),  # L2, what --threshold compares
                        "label": str(self.labels[int(j)]), "x": None if not np.isfinite(x) else float(x),
                        "y": None if not np.isfinite(y) else float(y)})
        return out


def sensor_model_of(index: PlaceIndex, where: str) -> SensorModel:
    """The embed model an index of sensor embeddings carries."""
    if not is_sensor_index(index.meta):
        raise PlacerecError(f"{where}: an index of images, not of sensor readings; query it with images")
    data = index.attachments.get(SENSOR_MODEL_FILE)
    if data is None:
        raise PlacerecError(f"{where}: {SENSOR_MODEL_FILE} is missing from the index; rebuild it (placerec index "
                            "build MANIFEST --model SENSOR.pt)")
    return SensorModel.from_bytes(data, f"{where}/{SENSOR_MODEL_FILE}")


def open_sensor_answerer(path: str | Path, k: int = 5, **kw: Any) -> SensorAnswerer | SensorIndex:
    """A :class:`SensorIndex` for an index directory, a :class:`SensorAnswerer` for a model file."""
    p = Path(path)
    if p.is_dir():
        return SensorIndex(p, k=k, **kw)
    if kw.get("threshold") is not None or kw.get("search_params"):
        raise OptionError(f"{p}: --threshold and --search-params apply to an index, not to a sensor model")
    return SensorAnswerer(p, k=k)


def is_sensor_target(path: str | Path) -> bool:
    """Is ``path`` a sensor model file or an index of sensor embeddings?"""
    from placerec.index.store import is_index_dir
    from placerec.sensors.training import is_sensor_model

    p = Path(path)
    if p.is_file():
        return is_sensor_model(p)
    if is_index_dir(p) and (p / "meta.json").is_file():
        import json

        try:
            return is_sensor_index(json.loads((p / "meta.json").read_text()))
        except (OSError, ValueError):
            return False  # the index loader says what is wrong
    return False


# --------------------------------------------------------------------------- build


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _embed_rows(model: SensorModel, manifest: Manifest, label: str, skip_bad: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    place_labels(manifest.rows, manifest.columns, label, str(manifest.source))  # fail early
    data = model.read(manifest, skip_bad)
    p = model.predict(data)
    ok = p["used"] != ""
    if not ok.any():
        raise PlacerecError(f"{manifest.source}: no row has a reading of {', '.join(model.spec.sensors)}")
    if not ok.all():
        log.warning("%s: %d row(s) have none of %s; left out", manifest.source, int((~ok).sum()),
                    ", ".join(model.spec.sensors))
    return p["embedding"], ok


def build_sensor_index(model_path: str | Path, manifest_path: str | Path, out_dir: str | Path,
                       factory: str = "Flat", label: str = "cell", split: str | None = None,
                       search_params: str | None = None, skip_bad: bool = False, overwrite: bool = False
                       ) -> PlaceIndex:
    """Embed the readings of every row of a manifest with a ``--task embed`` sensor model and write an
    index directory at ``out_dir`` (the model goes inside it).

    Raises:
        PlacerecError: ``out_dir`` exists and is neither a placerec index nor an empty folder (never
            replaced then), the model is not an embedding, or any input is bad.
    """
    from placerec.index.store import check_out_dir
    from placerec.inference.build import reference_rows

    check_out_dir(out_dir, [model_path, manifest_path], overwrite)
    model_path = Path(model_path)
    model = SensorModel(model_path)
    if model.spec.task != "embed":
        raise PlacerecError(f"{model_path}: a {model.spec.task} model answers on its own (placerec query/evaluate "
                            f"{model_path} ROWS.csv); an index needs one trained with --task embed")
    manifest = read_rows(manifest_path, model.spec.sensors, skip_bad).split(split)
    emb, ok = _embed_rows(model, manifest, label, skip_bad)
    meta: dict[str, Any] = {"sensor_model": {"file": str(model_path.resolve()), "sha256": _sha256(model_path),
                                             "sensors": list(model.spec.sensors),
                                             "spec": {**asdict(model.spec), "sensors": list(model.spec.sensors)}},
                            "label": label, "manifest": str(Path(manifest_path).resolve()),
                            "backend": {"built_with": "torch"}}
    index = PlaceIndex.build(emb[ok], reference_rows(manifest, ok), manifest.columns, factory, meta, search_params)
    index.attachments = {SENSOR_MODEL_FILE: model_path.read_bytes()}
    check_out_dir(out_dir, [model_path, manifest_path], overwrite)  # again: it may have changed while we embedded
    index.save(out_dir)
    return index


def add_sensor_rows(index_dir: str | Path, manifest_path: str | Path, split: str | None = None,
                    skip_bad: bool = False) -> tuple[PlaceIndex, int]:
    """Append a manifest's rows to an index of sensor embeddings with the index's own model (rows whose
    ``path`` is already in the index are skipped). Holds the index's writers' lock throughout."""
    from placerec.index.store import check_writable_index, index_lock
    from placerec.inference.build import new_rows, reference_rows

    with index_lock(index_dir):
        index = PlaceIndex.load(index_dir)
        check_writable_index(Path(index_dir))
        model = sensor_model_of(index, str(index_dir))
        manifest = read_rows(manifest_path, model.spec.sensors, skip_bad).split(split)
        fresh = new_rows(index, manifest, "row")
        if fresh is None:
            return index, 0
        manifest = fresh
        emb, ok = _embed_rows(model, manifest, recorded_label(index.meta, index_dir), skip_bad)
        index.add(emb[ok], reference_rows(manifest, ok), manifest.columns)
        index.save(index_dir)
    return index, int(ok.sum())


# --------------------------------------------------------------------------- evaluate


def evaluate_sensors(path: str | Path, manifest_path: str | Path, split: str | None = None,
                     out_dir: str | Path | None = None, k: int = 5, positives: str | None = None,
                     use: tuple[str, ...] | None = None, latency_samples: int = 20, skip_bad: bool = False,
                     overwrite: bool = False, **kw: Any) -> dict[str, Any]:
    """recall@k (classifiers and indexes), voted accuracy and metric error of a sensor model or an index of
    sensor embeddings on a manifest's rows of ``split``, scored as any localizer is
    (:func:`placerec.evaluation.evaluate.score`): with all its sensors (or ``use``), with each one missing,
    and with each one alone (``cases``). ``out_dir``: the report folder of the all-sensors case
    (:func:`placerec.evaluation.report.write_report`)."""
    check_counts(latency_samples)
    claim_report(out_dir, [path, manifest_path, *sample_folders(manifest_path)], overwrite)
    loc = open_sensor_answerer(path, k=k, **kw)
    sensors = _parse_use(loc.model, use, str(path))
    kind = positives or loc.label_kind
    Positives.parse(kind)
    loc.use, loc.skip_bad = sensors, skip_bad
    manifest = loc.read_manifest(manifest_path, skip_bad).split(split)
    if isinstance(loc, SensorIndex):
        warn_if_queries_are_references(manifest, loc.index.references, str(path))
    else:
        warn_if_queries_were_seen(manifest, loc.model, str(path))
    loc._kept = (manifest, loc.read(manifest, skip_bad, sensors))  # read once, answered with each case's sensors
    cases: dict[str, tuple[str, ...]] = {"all": sensors}
    if len(sensors) > 1:
        cases.update({f"without {s}": tuple(x for x in sensors if x != s) for s in sensors})
        cases.update({f"{s} only": (s,) for s in sensors})
    config = {"model" if Path(path).is_file() else "index": str(Path(path).resolve()),
              "queries": str(Path(manifest_path).resolve()), "split": split, "positives": kind, "k": k,
              "mode": loc.mode, "label": loc.label_kind, "sensors": list(sensors)}
    rows: dict[str, Any] = {}
    scored = {}
    for name, case_use in cases.items():
        loc.use = case_use
        scored[name] = sc = score(loc, manifest, kind, config, str(path), skip_bad=skip_bad)
        rows[name] = _case_row(sc, case_use, loc.mode != "regress")
    loc.use = sensors
    main = scored["all"]
    main.report.update(cases=rows, task=loc.model.spec.task, sensors=list(sensors))
    if getattr(loc.model, "members", None):  # a late fusion: how it weighs its members, and on what rows
        main.report["fusion_weights"] = loc.model.weights
        main.report["fusion_floors"] = loc.model.floors
    return finish(loc, main, out_dir, latency_samples, 0, [path, manifest_path], overwrite)


def warn_if_queries_were_seen(manifest: Manifest, model: Any, source: str) -> int:
    """How many queries are rows the model learnt from (its training manifest's rows not held out) or, for a late
    fusion, its weights were fitted on (split=tune of the same manifest); warned about: their scores flatter it."""
    trained_on = getattr(model, "trained_on", None)
    if not trained_on or Path(manifest.source).resolve() != Path(trained_on).resolve():
        return 0
    splits = [(r.get("split") or "train") for r in manifest.rows]
    seen = sum(s not in HELD_OUT for s in splits)
    cal = getattr(model, "calibration", None)
    tuned = sum(s == "tune" for s in splits) if cal and cal.get("split") == "tune" else 0
    if seen or tuned:
        log.warning("%d of %d queries are rows %s was %s: their scores flatter it; evaluate --split test",
                    seen + tuned, len(splits), source, "trained on" if seen and not tuned else
                    "weighed on (split=tune)" if tuned and not seen else "trained or weighed on")
    return seen + tuned


def _case_row(sc: Scored, use: tuple[str, ...], ranked: bool) -> dict[str, Any]:
    """One line of the cases table: how many rows were answered, recall, accuracy, error."""
    rep, e = sc.report, sc.report["error"]
    fin = e["count"] > 0
    return {"sensors": list(use), "queries": len(sc.results),
            "answered": int(sum(bool(r.extra.get("used")) for r in sc.results)),
            "accuracy": rep["accuracy"] if ranked else None, "recall": rep["recall"],
            "error_median_m": e["median_m"] if fin else None, "error_mean_m": e["mean_m"] if fin else None,
            "within_0.5m": e["within_0.5m"] if fin else None}


def format_sensor_report(report: dict[str, Any]) -> str:
    """The per-case table (all sensors, each missing, each alone) and the latency, as plain text."""
    lines = [f"{'sensors':28s} {'answered':>9s} {'recall@1':>9s} {'accuracy':>9s} {'median m':>9s} {'<=0.5 m':>8s}"]
    for name, r in report["cases"].items():
        r1 = (r.get("recall") or {}).get("1")
        rec = f"{100 * r1:.1f}%" if r1 is not None and np.isfinite(r1) else "-"
        acc = f"{100 * r['accuracy']:.1f}%" if r.get("accuracy") is not None and np.isfinite(r["accuracy"]) else "-"
        med = f"{r['error_median_m']:.3f}" if r.get("error_median_m") is not None else "-"
        w = f"{100 * r['within_0.5m']:.1f}%" if r.get("within_0.5m") is not None else "-"
        lines.append(f"{name:28s} {r['answered']:>9d} {rec:>9s} {acc:>9s} {med:>9s} {w:>8s}")
    lat = (report.get("latency") or {}).get("total")
    if lat:
        lines.append(f"latency per row at batch 1 (p50/p95): {lat['p50_ms']:.2f}/{lat['p95_ms']:.2f} ms")
    return "\n".join(lines)


__all__ = ["SENSOR_MODEL_FILE", "Ranked", "SensorAnswerer", "SensorIndex", "add_sensor_rows", "build_sensor_index",
           "evaluate_sensors", "format_sensor_report", "is_sensor_index", "is_sensor_target", "open_sensor_answerer"]
