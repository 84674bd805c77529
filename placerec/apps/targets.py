"""What a path names, and one function per verb that works on any of them.

A *target* is what answers "where is this?": an index directory of images, a classify or regress
checkpoint, a sensor model, or an index of sensor embeddings. ``query``, ``evaluate``, ``track``,
``serve``, ``index build`` and ``index add`` take any of them; this module is the one place that tells
them apart, so that the commands and the demo never branch on the kind themselves:

- :func:`open_localizer`: the :class:`~placerec.inference.localizer.Localizer` of a target;
- :func:`build_references` / :func:`add_references`: write or extend an index with an image embedder or
  a sensor model;
- :func:`evaluate_target`: the evaluation report of a target on a labelled manifest.

It sits above the image and the sensor stacks (:mod:`placerec.inference`, :mod:`placerec.sensors`) and
imports both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from placerec.core.errors import OptionError, PlacerecError
from placerec.index.store import PlaceIndex
from placerec.inference.localizer import Localizer
from placerec.inference.options import EmbedOptions
from placerec.sensors.query import is_sensor_target
from placerec.sensors.training import is_sensor_model


def _refuse(given: dict[str, Any], names: tuple[str, ...], why: str, tail: str = "only to images") -> None:
    """An OptionError naming the image-only options of ``names`` that were given (not None, not False)."""
    on = [f"--{n.replace('_', '-')}" for n in names if given.get(n) not in (None, False)]
    if on:
        raise OptionError(f"{why}: {', '.join(on)} {'applies' if len(on) == 1 else 'apply'} {tail}")


def _index_only(p: Path, kw: dict[str, Any]) -> None:
    """A checkpoint answers on its own: the options of an index's search do not apply to it."""
    if kw.get("threshold") is not None or kw.get("search_params"):
        raise OptionError(f"{p}: --threshold and --search-params apply to an index, not to a checkpoint")
    if kw.get("pairs") is not None:
        raise OptionError(f"{p}: --pairs pairs queries with reference images, which a checkpoint has not; evaluate "
                          "an index")


def _known(kw: dict[str, Any], names: tuple[str, ...], what: str) -> None:
    """Refuse keywords ``what`` does not take (a misspelt one would otherwise be dropped unsaid)."""
    unknown = sorted(set(kw) - set(names))
    if unknown:
        raise OptionError(f"{what} takes no {', '.join(unknown)} (it takes: {', '.join(names)}; decoding workers, "
                          "batch and backend go in options=EmbedOptions(...))")


def open_localizer(path: str | Path, k: int = 5, options: EmbedOptions = EmbedOptions(), **kw: Any) -> Localizer:
    """The localizer of any target (see the module docstring).

    Keywords only some kinds take: ``weighting``, ``threshold``, ``search_params`` (indexes),
    ``rotations`` (images: the yaw rotations each query is matched at; default an index's own, 1 for a
    checkpoint), ``geometry`` (images), ``sensors`` (the sensors a sensor model may use; a tuple of
    names).
    """
    p = Path(path)
    _known(kw, ("weighting", "threshold", "search_params", "rotations", "geometry", "sensors"), "open_localizer")
    if is_sensor_target(p):
        from placerec.sensors.query import open_sensor_answerer

        _refuse({**kw, "bf16": options.bf16}, ("geometry", "rotations", "bf16"), f"{p} answers sensor readings")
        loc = open_sensor_answerer(p, k=k, **{n: v for n, v in kw.items() if n in ("threshold", "search_params")})
        loc.use = kw.get("sensors")
        return loc
    if kw.get("sensors") is not None:
        raise OptionError(f"--sensors applies to sensor models and their indexes; {p} takes images")
    if p.is_file() and p.suffix.lower() in (".csv", ".json", ".txt", ".jpg", ".jpeg", ".png", ".faiss", ".npz"):
        raise PlacerecError(f"{p}: neither an index directory nor a placerec checkpoint (.pt); pass an index "
                            "built by placerec index build or a checkpoint written by placerec train")
    if p.is_file():
        from placerec.inference.predict import CheckpointLocalizer

        _index_only(p, kw)
        ck_kw = {n: v for n, v in kw.items() if n in ("geometry", "rotations") and v is not None}
        return CheckpointLocalizer(p, k=k, options=options, **ck_kw)
    from placerec.inference.query import IndexLocalizer

    ix_kw = {n: v for n, v in kw.items() if n in ("geometry", "weighting", "threshold", "search_params", "rotations")}
    return IndexLocalizer(p, k=k, options=options, **ix_kw)


def build_references(manifest: str | Path, out: str | Path, model: str | None = None, **kw: Any) -> PlaceIndex:
    """Write an index of ``manifest``'s references at ``out``: embedded by a sensor model
    (:func:`placerec.sensors.query.build_sensor_index`) or by an image embedder
    (:func:`placerec.inference.build.build_index`; ``model`` default efficientnet_lite0). ``kw``: the
    options of either (image-only ones given with a sensor model are refused)."""
    if model is not None and is_sensor_model(model):
        from placerec.sensors.query import build_sensor_index

        opts: EmbedOptions = kw.get("options") or EmbedOptions()
        given = {**kw, "bf16": opts.bf16, "features": opts.features, "size": kw.get("input_size"),
                 "backend": opts.backend != "auto"}
        _refuse(given, ("weights", "size", "int8", "features", "geometry", "bf16", "pooling", "descriptor",
                        "photometric", "rotations", "backend", "rerank"),
                f"{model} is a sensor model", "only to image embedders")
        return build_sensor_index(model, manifest, out, skip_bad=opts.skip_bad,
                                  **{n: v for n, v in kw.items()
                                     if n in ("factory", "label", "split", "search_params", "overwrite")})
    from placerec.inference.build import build_index

    return build_index(manifest, out, model=model or "efficientnet_lite0",
                       **{n: v for n, v in kw.items() if v is not None})


def add_references(index_dir: str | Path, manifest: str | Path, options: EmbedOptions = EmbedOptions(),
                   split: str | None = None) -> tuple[PlaceIndex, int]:
    """Append ``manifest``'s new rows to an index with the index's own embedder (image or sensor);
    returns the index and how many were added."""
    if is_sensor_target(index_dir):
        from placerec.sensors.query import add_sensor_rows

        return add_sensor_rows(index_dir, manifest, split, options.skip_bad)
    from placerec.inference.build import add_to_index

    return add_to_index(index_dir, manifest, options, split)


def evaluate_target(target: str | Path, queries: str | Path, options: EmbedOptions = EmbedOptions(),
                    **kw: Any) -> dict[str, Any]:
    """The evaluation report of any target on a labelled manifest (the report folder too, with
    ``out_dir``): :func:`placerec.sensors.query.evaluate_sensors`,
    :func:`placerec.evaluation.evaluate.evaluate_checkpoint` or :func:`placerec.evaluation.evaluate.evaluate_index`.
    ``kw``: ``positives``, ``k``, ``out_dir``, ``overwrite``, ``latency_samples``, ``split``, ``threshold``,
    ``search_params``, ``geometry``, ``rotations``, ``sensors``; those a kind does not take are refused."""
    p = Path(target)
    if options.engine.is_ray and (p.is_file() or is_sensor_target(p)):
        raise OptionError(f"--engine ray embeds the queries of an index directory; {p} is evaluated locally "
                          "(drop --engine)")
    from placerec.core.engine import session

    with session(options.engine):
        return _evaluate_target(p, queries, options, kw)


def _evaluate_target(p: Path, queries: str | Path, options: EmbedOptions, kw: dict[str, Any]) -> dict[str, Any]:
    common_names = ("positives", "k", "out_dir", "overwrite", "latency_samples", "split")
    _known(kw, (*common_names, "threshold", "search_params", "geometry", "rotations", "sensors", "rerun", "pairs"),
           "evaluate_target")
    common = {n: kw[n] for n in common_names if n in kw}
    if is_sensor_target(p):
        from placerec.sensors.query import evaluate_sensors

        _refuse({**kw, "features": options.features, "bf16": options.bf16}, ("features", "geometry", "rotations",
                "bf16", "rerun", "pairs"), f"{p} answers sensor readings")
        return evaluate_sensors(p, queries, use=kw.get("sensors"), skip_bad=options.skip_bad,
                                threshold=kw.get("threshold"), search_params=kw.get("search_params"), **common)
    if kw.get("sensors") is not None:
        raise OptionError(f"--sensors applies to sensor models and their indexes; {p} takes images")
    if p.is_file():
        from placerec.evaluation.evaluate import evaluate_checkpoint

        _index_only(p, kw)
        if options.features is not None:
            raise OptionError("--features needs an index directory: a checkpoint is evaluated without stored "
                              "embeddings")
        return evaluate_checkpoint(p, queries, options=options, rotations=kw.get("rotations") or 1,
                                   geometry=kw.get("geometry"), rerun=kw.get("rerun"), **common)
    from placerec.evaluation.evaluate import evaluate_index

    return evaluate_index(p, queries, options=options, threshold=kw.get("threshold"),
                          search_params=kw.get("search_params"), geometry=kw.get("geometry"),
                          rotations=kw.get("rotations"), rerun=kw.get("rerun"), pairs=kw.get("pairs"), **common)
