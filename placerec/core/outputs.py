"""What a command may write over: the one write-safety rule every placerec writer goes through.

A command writes its result (a file or a folder) only

* to a **new** path (an empty folder counts as new), or
* over a result **of its own kind that placerec wrote**, recognised by its content (a checkpoint's
  ``format``, an ONNX file's ``placerec_digest``, a figure's ``Software: placerec`` tag, a table's
  columns, a report's ``report.json``, a data set's ``scene.json``, ...), never by its name, and
  then only with ``--overwrite`` (``--resume`` where a run is continued) when that replaces a
  previous result;
* never over one of the command's **inputs** or inside an input folder (paths compared after
  resolving symlinks: a link to a data file is that data file);
* never into a folder that holds **files it did not write** (a report folder with the user's notes
  in it is refused, so that replacing it loses nothing).

:func:`claim` applies the rule before anything is computed, so a refusal costs nothing and writes
nothing. The writing itself is atomic (:mod:`placerec.core.io`), and a replaced file or folder keeps
its permissions.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from placerec.core.errors import OptionError
from placerec.core.io import FIGURE_TAG, torch_dict


@dataclass(frozen=True)
class Kind:
    """One kind of result: ``noun`` names it in messages; ``own(path)`` is None when ``path`` (which
    exists) is a result of this kind placerec wrote, else why not (starting ``is ...`` where it is
    placerec's but another command's: the whole predicate of the message); a folder kind lists the top-level
    ``names`` it writes (``*`` ends a prefix), others in it are the user's."""

    noun: str
    folder: bool
    own: Callable[[Path], str | None]
    names: tuple[str, ...] = field(default=())
    entries: Callable[[Path], list[str]] | None = None  # the folder's foreign entries, where names cannot say

    def foreign_entries(self, path: Path) -> list[str]:
        """Entries of the folder ``path`` this kind never writes; hidden ones count (a ``.git`` or a
        ``.notes`` is the user's), bar the temporary files of an interrupted atomic write."""
        if self.entries is not None:
            return self.entries(path)

        def known(name: str) -> bool:
            return any(name == n or (n.endswith("*") and name.startswith(n[:-1])) for n in self.names)

        return sorted(e.name for e in path.iterdir() if not known(e.name) and not is_leftover(e.name))


def _check_writable(real: Path, what: str) -> None:
    """Refuse, before any work, an output whose folder cannot be written: a result is written beside itself
    and switched in, so the nearest existing folder above ``real`` must take new entries (a read-only mount,
    or permissions; a local build into one did all its embedding before failing on its lock file)."""
    if real.is_dir() and os.path.ismount(real):  # replaced by a rename at the end, which a mount point refuses
        raise OptionError(f"{what}: is a mount point; name a folder inside it (e.g. {real / 'out'})")
    folder = next((p for p in real.parents if p.exists()), None)
    if folder is not None and folder.is_dir() and not os.access(folder, os.W_OK | os.X_OK):
        raise OptionError(f"{what}: {folder} is not writable (a read-only file system, or its permissions); "
                          "write to a writable folder")


def claim(out: str | Path, kind: Kind, inputs: Iterable[str | Path | None] = (), overwrite: bool = False,
          option: str = "--out", continues: bool = False, hint: str = "--overwrite") -> Path:
    """Check that the command may write ``kind`` at ``out``; return ``out``.

    Args:
        inputs: the command's input files and folders (None entries are skipped).
        overwrite: the user asked to replace an earlier result.
        continues: the command adds to an earlier result of its own instead of replacing it (index
            add, a resumed run, the demo's finished stages): no ``--overwrite`` needed.
        hint: the option that allows the replacement, for the message.

    Raises:
        OptionError: one line naming ``out``, what it is and what to do.
    """
    out = Path(out)
    what = f"{option} {out}".strip()
    real = out.resolve()
    via = f" (a link to {real})" if out.is_symlink() else ""
    for given in inputs:
        if given is None:
            continue
        inp = Path(given).resolve()
        if real == inp:
            raise OptionError(f"{what}: is an input of this command{via}; name a new {_target(kind)}")
        if inp.is_dir() and real.is_relative_to(inp):
            raise OptionError(f"{what}: lies inside the input folder {given}; name a {_target(kind)} outside it")
        if kind.folder and inp.is_relative_to(real):
            raise OptionError(f"{what}: holds the input {given}; name a new {_target(kind)}")
    for parent in real.parents:  # an index holds only its own files: anything else there stops index add
        if kind.noun != "index" and (json_object(parent / "meta.json") or {}).get("format") == "placerec.index":
            raise OptionError(f"{what}: lies inside the index {parent}; name a {_target(kind)} outside it")
    if kind.folder:
        cwd = Path.cwd().resolve()
        if real == cwd or real in cwd.parents:
            raise OptionError(f"{what}: is the current folder (or holds it); name a new folder")
    _check_writable(real, what)
    if not out.exists():
        if out.is_symlink():
            raise OptionError(f"{what}: is a broken link; remove it or name a new {_target(kind)}")
        for parent in real.parents:
            if parent.exists() and not parent.is_dir():
                raise OptionError(f"{what}: {parent} is a file, not a folder; name another {_target(kind)}")
        return out
    if kind.folder and not real.is_dir():
        raise OptionError(f"{what}: is a file{via}; name a new folder for the {kind.noun}")
    if not kind.folder and real.is_dir():
        raise OptionError(f"{what}: is a folder; name the {kind.noun} file to write")
    if not kind.folder and not real.stat().st_mode & 0o222:
        raise OptionError(f"{what}: is read-only{via}; make it writable to replace it, or name a new file")
    if kind.folder and not any(real.iterdir()):
        return out  # an empty folder is as good as a new one
    why = kind.own(real)
    if why is not None and why.startswith("is "):  # placerec's, but another command's result
        raise OptionError(f"{what}: exists{via} and {why}; a command replaces only what it wrote itself: name a "
                          f"new {_target(kind)}")
    if why is not None:
        raise OptionError(f"{what}: exists{via} and is not a placerec {kind.noun} ({why}); placerec writes only over "
                          f"its own results: name a new {_target(kind)}")
    if kind.folder and (kind.names or kind.entries):
        extra = kind.foreign_entries(real)
        if extra:
            more = f" and {len(extra) - 3} more" if len(extra) > 3 else ""
            raise OptionError(f"{what}: holds files this command did not write ({', '.join(extra[:3])}{more}), which "
                              f"replacing it would lose; move them out or name a new folder")
    if not (overwrite or continues):
        how = f"pass {hint} to replace it" if hint == "--overwrite" else f"pass {hint}"
        raise OptionError(f"{what}: holds an earlier {kind.noun}{via}; {how}, or name a new {_target(kind)}")
    return out


def is_leftover(name: str) -> bool:
    """A temporary file of an atomic write (``.NAME.xxxx.tmp``) or a folder's completion marker."""
    return name == ".complete" or (name.startswith(".") and name.endswith(".tmp"))


def _target(kind: Kind) -> str:
    return "folder" if kind.folder else "file"


# ----------------------------------------------------------------------------- recognisers


def checkpoint(*formats: str, noun: str = "checkpoint", run: str = "") -> Kind:
    """A torch file whose ``format`` is one of ``formats`` (e.g. ``placerec.checkpoint``); with ``run``
    (``train``, ``adapt``, ``pretrain``) an image model that command wrote (:func:`image_run`)."""

    def own(path: Path) -> str | None:
        obj = torch_dict(path) or {}  # read once: the unpickler walks a whole training state (0.1-0.2 s)
        fmt = obj.get("format") if isinstance(obj.get("format"), str) else None
        if fmt not in formats:
            return f"a placerec file of another kind ({fmt})" if fmt else "not a placerec checkpoint"
        made_by = image_run(obj) if run else run
        if made_by != run:
            return f"is a model placerec {made_by} wrote, not placerec {run}"
        return None

    return Kind(noun, False, own)


def image_run(checkpoint: Path | dict[str, Any]) -> str:
    """Which command wrote an image model checkpoint (a path, or the dict read from it): ``pretrain`` (the
    pretext), ``adapt`` (an adapted embedder) or ``train``."""
    obj = checkpoint if isinstance(checkpoint, dict) else torch_dict(checkpoint) or {}
    head = obj.get("head")
    if obj.get("task") == "pretext":
        return "pretrain"
    return "adapt" if isinstance(head, dict) and head.get("adapted") else "train"


def _onnx_own(path: Path) -> str | None:
    try:
        import onnx

        m = onnx.load(str(path), load_external_data=False)
    except Exception:
        return "not an ONNX model"
    if not any(p.key == "placerec_digest" for p in m.metadata_props):
        return "an ONNX model placerec did not export"
    return None


ONNX = Kind("ONNX export", False, _onnx_own)


def is_figure(path: Path) -> bool:
    """Is ``path`` a PNG or JPEG placerec wrote (its ``Software`` tag; a data set's images have none)?"""
    try:
        with path.open("rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    if head.startswith(b"\x89PNG"):
        return b"tEXtSoftware\x00" + FIGURE_TAG in head
    if head.startswith(b"\xff\xd8"):
        return b"\xff\xfe" + (len(FIGURE_TAG) + 2).to_bytes(2, "big") + FIGURE_TAG in head
    return False


FIGURE = Kind("figure", False, lambda p: None if is_figure(p) else "an image or file it did not make")


def text_head(path: Path) -> str | None:
    """The first 4 KB of a text file (UTF-8 without NUL bytes: a CSV), None for anything else."""
    try:
        with path.open("rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if b"\0" in head:
        return None
    try:
        return head.decode("utf-8")
    except UnicodeDecodeError as e:  # a multi-byte character cut at 4 KB is still text
        return head[:e.start].decode("utf-8") if e.start >= len(head) - 3 else None


def table(*columns: str, noun: str = "table") -> Kind:
    """A CSV whose header has ``columns`` (the ones only this command writes)."""

    def own(path: Path) -> str | None:
        head = text_head(path)
        if head is None:
            return "not a CSV: a model, sweep or image?"
        header = head.splitlines()[0].strip().split(",") if head else []
        if not set(columns) <= set(header):
            return f"no {', '.join(columns)} column: a data set's manifest?"
        return None

    return Kind(noun, False, own)


def json_object(path: Path) -> dict | None:
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def folder(noun: str, marker: str, names: tuple[str, ...], test: Callable[[dict], bool] = lambda _: True) -> Kind:
    """A folder this command writes whole: ``marker`` (a JSON object that ``test`` accepts) proves
    it; ``names`` are the entries it may hold."""

    def own(path: Path) -> str | None:
        obj = json_object(path / marker)
        if obj is None or not test(obj):
            return f"no placerec {marker}"
        return None

    return Kind(noun, True, own, (marker, *names))


# every report kind's files (evaluate, evaluate --track, sensors): a report folder holds only these
REPORT_FILES = ("report.json", "per_query.csv", "frames.csv", "recall_at_k.png", "error_histogram.png",
                "confusion.png", "worst_queries.png", "trajectory.png")
REPORT_TABLES = {"per_query.csv": ("query",), "frames.csv": ("sequence", "frame")}


def _report_foreign(path: Path) -> list[str]:
    """Entries of a report folder that are not a report's: other names, and a report's names holding a
    user's file (a photo without placerec's tag, a CSV without the report's columns)."""
    extra = []
    for e in path.iterdir():
        if is_leftover(e.name):
            continue
        if e.name not in REPORT_FILES or e.is_dir():
            extra.append(e.name)
        elif e.suffix == ".png" and not is_figure(e):
            extra.append(e.name)
        elif e.name in REPORT_TABLES and table(*REPORT_TABLES[e.name]).own(e) is not None:
            extra.append(e.name)
    return sorted(extra)


def _is_report(path: Path) -> str | None:
    """None when ``path/report.json`` is evaluate's, --track's or the sensors' report (its config and results)."""
    o = json_object(path / "report.json") or {}
    if isinstance(o.get("config"), dict) and any(k in o for k in ("queries", "tracker", "cases")):
        return None
    return "no placerec report.json"


REPORT = Kind("report", True, _is_report, entries=_report_foreign)


# ----------------------------------------------------------------------------- the commands' outputs

IMAGE_MODEL = "placerec.checkpoint"
SENSOR_MODEL = "placerec.sensor_model"
ODOMETRY_MODEL = "placerec.lidar_odometry"


def check_checkpoint_out(out: str | Path, inputs: Iterable[str | Path | None] = (), fmt: str = IMAGE_MODEL,
                         resume: bool = False, overwrite: bool = False, run: str = "") -> Path:
    """The rule for a training run's ``--out`` (the model), its ``OUT.last.pt`` and the log, plot and
    config beside it: each new, or an earlier run's of this kind (``fmt``) continued with
    ``resume`` or replaced with ``overwrite``; never an input of the run, never inside an input
    folder (its plot would be read as an image by the next run over that folder).

    Raises:
        OptionError: naming the file and what to do.
    """
    out = check_run_name(out)
    if resume and overwrite:
        raise OptionError("--resume continues the run in --out and --overwrite replaces it; give one of them")
    kind = checkpoint(fmt, noun="run's checkpoint", run=run)  # run: train, adapt or pretrain (image models)
    inputs = [i for i in inputs if i is not None]
    for f in (out, out.with_suffix(".last.pt")):
        claim(f, kind, inputs, overwrite, continues=resume, hint="--resume to continue it or --overwrite to start "
                                                                  "afresh")
    sides = {out.with_suffix(".log.csv"): table("epoch", noun="run log"), out.with_suffix(".png"): FIGURE,
             out.with_suffix(".config.json"): Kind("run config", False, _run_config)}
    earlier = out.exists() or out.with_suffix(".last.pt").exists()
    for f, side in sides.items():
        if f.exists() and any(Path(i).resolve() == f.resolve() for i in inputs):
            raise OptionError(f"--out {out}: the run would write its log, plot or config to {f}, an input of this "
                              "run; name another --out")
        if not earlier and f.exists():
            raise OptionError(f"--out {out}: {f} exists and no run into {out} wrote it (a run writes its log, plot "
                              "and config beside the model); name a new --out, or move that file")
        claim(f, side, inputs, overwrite=True)  # an earlier run's own: replaced with it, never a file of the user's
    return out


def _run_config(path: Path) -> str | None:
    obj = json_object(path)
    return None if obj is not None and ("optim" in obj or "spec" in obj) else "not a run's config (no optim or spec)"


def check_run_name(out: str | Path) -> Path:
    """A training run's ``--out`` must name a model file ``NAME.pt``: the run writes ``NAME.last.pt``,
    ``NAME.log.csv``, ``NAME.png`` and ``NAME.config.json`` beside it (``--out run.png`` would put the
    plot over the model, ``a.pth`` would share ``a.pt``'s files)."""
    out = Path(out)
    if out.is_dir():
        beside = out.parent / f"{out.name.rstrip('/') or 'model'}.pt"  # not inside: it may be the data
        raise OptionError(f"--out {out}: is a folder; name the checkpoint file to write (e.g. {beside})")
    if out.name.endswith(".last.pt"):
        raise OptionError(f"--out {out}: ends in .last.pt, the name of a run's resumable checkpoint; name the model "
                          f"file, e.g. {out.name[:-len('.last.pt')]}.pt")
    if out.suffix != ".pt" or not out.stem:
        raise OptionError(f"--out {out}: name the model file NAME.pt (the run writes NAME.last.pt, NAME.log.csv, "
                          "NAME.png and NAME.config.json beside it)")
    return out


def check_table_out(out: str | Path, inputs: Iterable[str | Path | None] = (), overwrite: bool = False,
                    own: tuple[str, ...] = ()) -> Path:
    """The rule for a CSV ``--out`` whose header has the columns ``own`` (only this command writes them)."""
    return claim(out, table(*own), inputs, overwrite)


def check_image_out(out: str | Path, inputs: Iterable[str | Path | None] = (), overwrite: bool = False,
                    continues: bool = False, option: str = "--out") -> Path:
    """The rule for a figure ``--out`` (PNG or JPEG): new, or a figure placerec wrote with ``overwrite``
    (``continues``: this command's default name, replaced each time); never a data set's image."""
    out = Path(out)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise OptionError(f"{option} {out}: name a .png or .jpg file")
    return claim(out, FIGURE, inputs, overwrite, continues=continues, option=option)


def path_inputs(spec: str | Path | None) -> list[Path]:
    """``[spec]`` where an option value names an existing file (``--init pretext.pt``), else ``[]``
    (``--init imagenet``)."""
    if spec is None:
        return []
    p = Path(spec)
    return [p] if p.is_file() else []
