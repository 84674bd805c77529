"""Compare preprocessing choices on the user's own labelled queries (``placerec evaluate --compare``).

The choices that change accuracy and that an index records (so that queries get them too):
``model`` (a backbone name or a checkpoint), ``pooling`` (``avg``, ``gem``: backbone names only),
``descriptor`` (``STAGE[:REGIONS]``, e.g. ``mb5+mb6:3x3`` or ``global``: backbone names only),
``photometric`` (brightness and contrast, :mod:`placerec.data.photometric`: backbone names only),
``size`` (network input side) and ``geometry`` (camera model and crop: ``circle``, ``frame``,
``equirect``, ``perspective``, ``catadioptric``, or numbers). Each variant is the index's own
settings with the named ones changed; an index of the same references is built for it in a
temporary folder (Flat, exact), evaluated on the same queries, and dropped.

Choosing on the queries a table reports flatters the winner (issue #44): with ``tune`` (a manifest of
other labelled queries: its ``split=tune`` rows where it has a split column, else all its rows) the
variants are ranked on the tuning queries and the queries are only scored; without it the table says
that the best was chosen on the queries it scores.
"""

from __future__ import annotations

import itertools
import logging
import tempfile
from pathlib import Path
from typing import Any

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import write_manifest
from placerec.data.omni import MAX_SIZE
from placerec.models.embedder import descriptor_text

log = logging.getLogger(__name__)

KEYS = ("model", "pooling", "descriptor", "photometric", "size", "geometry", "rerank")
MAX_VARIANTS = 8


def parse_compare(spec: str) -> dict[str, list[str]]:
    """``"pooling=avg,gem;size=64,96"`` -> ``{"pooling": ["avg", "gem"], "size": ["64", "96"]}``
    (``geometry`` values are separated by ``|`` since a geometry holds commas)."""
    out: dict[str, list[str]] = {}
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        key, eq, vals = part.partition("=")
        key = key.strip()
        if not eq or key not in KEYS:
            raise OptionError(f"--compare {spec!r}: expected KEY=V1,V2[;KEY=...] with KEY one of {', '.join(KEYS)}")
        sep = "|" if key == "geometry" else ","
        if key in out:
            raise OptionError(f"--compare {spec!r}: {key} is named twice; list its values once ({key}=V1{sep}V2)")
        values = [v.strip() for v in vals.split(sep)]
        if not any(values):
            raise OptionError(f"--compare {spec!r}: {key} has no values")
        if not all(values):
            raise OptionError(f"--compare {spec!r}: {key} has an empty value (values are separated by {sep!r}, "
                              "without one at either end)")
        if key == "geometry":
            from placerec.data.omni import CameraGeometry

            for g in values:
                try:
                    CameraGeometry.parse(g)
                except OptionError as e:
                    hint = " (geometries are separated by |, e.g. geometry=circle|frame)" if "," in g else ""
                    raise OptionError(f"--compare {spec!r}: geometry {g!r}: {e}{hint}") from None
        if key == "size" and not all(v.isdigit() and 32 <= int(v) <= MAX_SIZE for v in values):
            raise OptionError(f"--compare {spec!r}: size values are whole pixels in [32, {MAX_SIZE}]")
        if key == "rerank" and not all(v.isdigit() and int(v) <= 100 for v in values):
            raise OptionError(f"--compare {spec!r}: rerank values are candidates in [0, 100] (0: none)")
        if key == "pooling" and not set(values) <= {"avg", "gem"}:
            raise OptionError(f"--compare {spec!r}: pooling is avg or gem")
        if key == "photometric":
            from placerec.data.photometric import canonical

            values = [canonical(v) for v in values]
        out[key] = values
    if not out:
        raise OptionError("--compare needs at least one KEY=V1,V2 (e.g. pooling=avg,gem)")
    n = 1
    for v in out.values():
        n *= len(v)
    if n > MAX_VARIANTS:
        raise OptionError(f"--compare {spec!r}: {n} variants; compare at most {MAX_VARIANTS} at once")
    return out


def tuning_queries(tune: str | Path, queries: str | Path, split: str | None, skip_bad: bool = False) -> str | None:
    """The split of ``tune`` that holds its tuning queries (``"tune"`` where it has a split column, else None:
    all its rows); refused when they share an image with the scored queries (``queries``' ``split``)."""
    rows = _query_rows(tune, skip_bad)
    tune_split = "tune" if "split" in rows.columns else None
    if tune_split and not any(r["split"] == "tune" for r in rows.rows):
        found = ", ".join(sorted({r["split"] for r in rows.rows}))
        raise PlacerecError(f"--tune {tune}: it has a split column but no split=tune rows (found: {found}); "
                            "mark the tuning queries split=tune, or pass a manifest of them alone")
    shared = set(rows.split(tune_split).files) & set(_query_rows(queries, skip_bad).split(split).files)
    if shared:
        raise OptionError(f"--tune {tune}: {len(shared)} of its tuning queries are among the queries scored "
                          f"(e.g. {sorted(shared)[0]}); tune on other queries, or drop --tune")
    return tune_split


def _query_rows(path: str | Path, skip_bad: bool = False) -> Any:
    """The queries of a manifest, an image folder or a public benchmark's folder, as evaluate reads them."""
    from placerec.data.layouts import detect_layout, read_layout
    from placerec.data.manifest import read_manifest

    return read_layout(path).queries if detect_layout(path) else read_manifest(path, skip_bad=skip_bad)


def compare(index_dir: str | Path, queries: str | Path, spec: str, split: str | None = None,
            options: Any = None, k: int = 5, positives: str | None = None,
            tune: str | Path | None = None) -> list[dict[str, Any]]:
    """Evaluate the index as built and every variant of ``spec`` (:func:`parse_compare`) on ``queries``; rows
    with ``variant``, the settings, ``recall`` and ``accuracy``, best first: by recall@1 on ``queries``, or on
    ``tune``'s tuning queries (:func:`tuning_queries`; ``tune_recall``, ``tune_accuracy`` in each row)."""
    from dataclasses import replace

    from placerec.data.omni import CameraGeometry
    from placerec.evaluation.evaluate import evaluate_index
    from placerec.index.store import PlaceIndex
    from placerec.inference.build import build_index
    from placerec.inference.onnx_backend import release_sessions
    from placerec.inference.options import EmbedOptions
    from placerec.models.registry import BACKBONES

    choices, options = parse_compare(spec), options or EmbedOptions()
    tune_split = tuning_queries(tune, queries, split, options.skip_bad) if tune is not None else None
    index = PlaceIndex.load(index_dir, require=("model", "geometry"))
    meta = index.meta
    rec = meta["model"]
    base = {"model": rec["spec"], "pooling": rec["config"].get("pooling", "gem"),
            "descriptor": descriptor_text(rec["config"]), "photometric": rec["config"].get("photometric", "model"),
            "size": str(rec["config"].get("input_size") or ""), "geometry": meta["geometry"].get("model", "circle"),
            "rerank": str((meta.get("rerank") or {}).get("shortlist", 0))}
    weights = rec["config"].get("init")
    rows = []
    keys = list(choices)
    variants = _variants(choices, base, CameraGeometry.from_dict(meta["geometry"]))  # all checked before any work
    quiet = _fair_options(replace(options, cache_dir=None, features=None), rec, index_dir)

    def run(idx: Path, variant: str, settings: dict[str, str]) -> None:
        rep = evaluate_index(idx, queries, positives=positives, k=k, split=split, options=quiet, latency_samples=2)
        rows.append({"variant": variant, **settings, "recall": rep["recall"], "accuracy": rep["accuracy"],
                     **_tuning_scores(idx, tune, tune_split, positives, k, quiet)})
        release_sessions()  # the next variant is another model: its session need not sit beside this one's

    run(Path(index_dir), "as built", base)
    with tempfile.TemporaryDirectory(prefix="placerec-compare-") as tmp:
        refs = Path(tmp) / "references.csv"
        write_manifest(refs, index.references, index.columns)  # type: ignore[arg-type]
        for n, (combo, settings, geo) in enumerate(variants):
            model = settings["model"]
            named = model in BACKBONES
            kw: dict[str, Any] = {"model": model, "rerank": int(settings["rerank"])}
            if named:
                kw.update(pooling=settings["pooling"], photometric=settings["photometric"],
                          descriptor=settings["descriptor"],
                          input_size=int(settings["size"]) if settings["size"] else None,
                          weights=weights if model == base["model"] and weights not in (None, "") else None)
            idx = Path(tmp) / f"variant{n}"
            log.info("compare: building %s", ", ".join(f"{k_}={settings[k_]}" for k_ in keys))
            built = build_index(refs, idx, label=meta.get("label", "cell"), options=quiet, geometry=geo, **kw)
            if not named:  # a checkpoint's own pooling and size, for the table
                cfg = built.meta["model"]["config"]
                settings = {**settings, "pooling": cfg.get("pooling", "gem"), "descriptor": descriptor_text(cfg),
                            "photometric": cfg.get("photometric", "model"), "size": str(cfg.get("input_size") or "")}
            run(idx, ", ".join(f"{k_}={v}" for k_, v in zip(keys, combo)), settings)
    on = ("tune_recall", "tune_accuracy") if tune is not None else ("recall", "accuracy")
    rows.sort(key=lambda r: (-r[on[0]].get("1", 0.0), -(r[on[1]] if r[on[1]] == r[on[1]] else 0.0)))
    for r in rows:  # what the rebuild hint names: the index's own references, labels and a new folder beside it
        r["manifest"] = meta.get("manifest") or "REFERENCES.csv"
        r["split"] = meta.get("split")  # the rows of it the index was built from (None: all; older indexes: unknown)
        r["label"] = meta.get("label", "cell")
        r["index"] = str(index_dir)
    return rows


def _tuning_scores(idx: Path, tune: str | Path | None, tune_split: str | None, positives: str | None, k: int,
                   options: Any) -> dict[str, Any]:
    """``tune_recall``, ``tune_accuracy`` and ``tune`` of an index on the tuning queries (none without them)."""
    if tune is None:
        return {}
    from placerec.evaluation.evaluate import evaluate_index

    t = evaluate_index(idx, tune, positives=positives, k=k, split=tune_split, options=options, latency_samples=0)
    return {"tune_recall": t["recall"], "tune_accuracy": t["accuracy"], "tune": str(tune)}


def _variants(choices: dict[str, list[str]], base: dict[str, str], recorded: Any
              ) -> list[tuple[tuple[str, ...], dict[str, str], Any]]:
    """(values, settings, geometry) of every combination of ``choices`` but the index's own, each
    checked (a model name or checkpoint file; a checkpoint's pooling and size left alone; a centre
    inside the index's frames) before anything is built."""
    from placerec.data.omni import ModelOnly
    from placerec.models.registry import BACKBONES

    keys = list(choices)
    variants = []
    for combo in itertools.product(*(choices[k_] for k_ in keys)):
        settings = {**base, **dict(zip(keys, combo))}
        model = settings["model"]
        if model in BACKBONES:  # one spelling of each descriptor (global is last:global), refused before any work
            from placerec.models.embedder import EmbedderConfig, describe_descriptor, parse_descriptor

            stage, regions = parse_descriptor(model, settings["descriptor"])
            settings["descriptor"] = describe_descriptor(EmbedderConfig(backbone=model, stage=stage, regions=regions))
        if settings == base:
            continue
        if model not in BACKBONES and not Path(model).is_file():
            raise OptionError(f"--compare model={model}: neither a backbone ({', '.join(BACKBONES)}) nor a checkpoint "
                              "file")
        if model not in BACKBONES and any(settings[k_] != base[k_]
                                          for k_ in ("pooling", "descriptor", "photometric", "size")):
            raise OptionError(f"--compare: {model} is a checkpoint; its pooling, descriptor, photometric and input "
                              "size are fixed (compare them on a backbone name, e.g. model=efficientnet_lite0)")
        geo = _geometry(settings["geometry"], recorded)
        if recorded.width and not isinstance(geo, ModelOnly) and not (
                0 <= geo.cx < recorded.width and 0 <= geo.cy < recorded.height):
            raise OptionError(f"--compare geometry={settings['geometry']}: its centre lies outside the index's "
                              f"{recorded.width}x{recorded.height} frames")
        variants.append((combo, settings, geo))
    return variants


def _fair_options(quiet: Any, rec: dict[str, Any], index_dir: str | Path) -> Any:
    """One fp32 backend for every variant, measured once: the comparison is of preprocessing, not of backends."""
    from dataclasses import replace

    if quiet.backend != "auto" or quiet.bf16:
        return quiet
    from placerec.inference.backends import choose
    from placerec.models.embedder import load_recorded_model

    model = load_recorded_model(rec, str(index_dir))
    quiet = replace(quiet, backend=choose(model, quiet, allow_bf16=False).backend)
    log.info("compare: every variant embeds with %s (fp32)", quiet.backend)
    return quiet


def _geometry(spec: str, recorded: Any) -> Any:
    """The index's own geometry with the model ``spec`` names (its measured circle kept), or the
    geometry ``spec`` spells out in numbers."""
    from dataclasses import replace

    from placerec.data.omni import CameraGeometry, ModelOnly

    geo = CameraGeometry.parse(spec)
    if not isinstance(geo, ModelOnly):
        return geo
    if geo.model in ("equirect", "perspective"):
        return CameraGeometry.whole_frame(geo.model, recorded.width, recorded.height)
    if recorded.has_circle:
        return replace(recorded, model=geo.model, r_inner=recorded.r_inner if geo.model != "circle" else 0.0)
    return geo  # a circle model for an index of whole frames: detect the circle


def format_compare(rows: list[dict[str, Any]]) -> str:
    """A table, best first, and which one is best, and what it was chosen on."""
    tuned = "tune_recall" in rows[0]
    head = ["variant", "model", "pooling", "descriptor", "photometric", "size", "geometry", "rerank"] + (
        ["tuning recall@1"] if tuned else []) + ["recall@1", "recall@5", "accuracy"]
    body = [[r["variant"], Path(str(r["model"])).name, r["pooling"], r["descriptor"], r["photometric"],
             r["size"] or "-", r["geometry"], r.get("rerank", "0")]
            + ([f"{100 * r['tune_recall'].get('1', float('nan')):.1f}%"] if tuned else [])
            + [f"{100 * r['recall'].get('1', float('nan')):.1f}%", f"{100 * r['recall'].get('5', float('nan')):.1f}%",
               f"{100 * r['accuracy']:.1f}%" if r["accuracy"] == r["accuracy"] else "-"] for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    lines += ["  ".join(str(x).ljust(w) for x, w in zip(b, widths)) for b in body]
    best = rows[0]
    r1 = 100 * best["recall"].get("1", float("nan"))
    lines.append(f"best: {best['variant']} "
                 + (f"(chosen on the tuning queries of {best['tune']}: recall@1 "
                    f"{100 * best['tune_recall'].get('1', float('nan')):.1f}% there, {r1:.1f}% on these queries)"
                    if tuned else f"(recall@1 {r1:.1f}%, chosen and scored on the same queries: expect less on new "
                    "ones; --tune names other labelled queries to choose on)")
                 + ("" if best["variant"] == "as built" else
                    f"; rebuild the index with it (placerec index build {best.get('manifest', 'REFERENCES.csv')} "
                    f"--out {_new_dir(best.get('index'))} {rebuild_flags(best, rows)})"))
    return "\n".join(lines)


def _new_dir(index: str | None) -> str:
    """A folder name for the rebuilt index beside the compared one (``index build`` refuses an existing one)."""
    return f"{str(index).rstrip('/')}_best" if index else "NEW_INDEX"


def rebuild_flags(best: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    """The ``index build`` flags that make ``best``: the model always; pooling, size and photometric only for a
    backbone name (a checkpoint fixes its own); the geometry only where it differs from the index's; --rerank
    where it is not the default."""
    from placerec.models.registry import BACKBONES

    built = next(r for r in rows if r["variant"] == "as built")
    flags = [f"--split {best['split']}"] if best.get("split") else []  # its references, not the queries beside them
    flags.append(f"--model {best['model']}")
    if best["model"] in BACKBONES:
        flags += [f"--pooling {best['pooling']}", f"--descriptor {best['descriptor']}"]
        flags += [f"--size {best['size']}"] if best["size"] else []
        if best.get("photometric", "model") != "model":
            flags.append(f"--photometric {best['photometric']}")
    if best["geometry"] != built["geometry"]:
        flags.append(f"--geometry {best['geometry']}")
    if best.get("rerank", "10") != "10":  # 10: the default
        flags.append(f"--rerank {best['rerank']}")
    if best.get("label", "cell") != "cell":  # what the compared index voted on
        flags.append(f"--label {best['label']}")
    return " ".join(flags)
