"""What every command group shares: the Typer apps, the option types, one-line user errors, logging
setup and the small parsers of option values."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
import typer.core

from placerec.core import progress
from placerec.core.errors import OptionError, PlacerecError, one_line, os_error_line

try:  # typer >= 0.2x carries its own copy of click
    from typer._click import exceptions as click_errors  # noqa: F401  (main's)
    from typer._click.globals import get_current_context
except ImportError:  # pragma: no cover - older typer on click
    from click import get_current_context  # type: ignore[no-redef]


def _app(**kw: Any) -> typer.Typer:
    """A Typer app with click's plain help layout: rich's panels squeeze the help of commands with
    many options into narrow columns at 80 columns."""
    return typer.Typer(rich_markup_mode=None, **kw)


app = _app(help="placerec: localise a robot from one omnidirectional image.", no_args_is_help=True,
           add_completion=False, pretty_exceptions_enable=False)


index_app = _app(help="Build, extend and inspect index directories.", no_args_is_help=True)


synth_app = _app(help="The built-in synthetic omnidirectional warehouse.", no_args_is_help=True)


class DefaultCommandGroup(typer.core.TyperGroup):
    """A group whose arguments run its ``run`` command unless they name another subcommand."""

    def parse_args(self, ctx, args):  # type: ignore[no-untyped-def]
        if not args or args[0] not in self.commands:
            # ``pretrain --help`` shows the training options (which name preview); no arguments is a
            # missing argument (exit 2), as for every other command
            args = ["run", *args]
        return super().parse_args(ctx, args)


pretrain_app = _app(
    cls=DefaultCommandGroup,
    help="Self-supervised radial-patch pretraining: placerec pretrain UNLABELLED --out CKPT, "
         "or placerec pretrain preview IMAGE.")


embed_app = _app(
    cls=DefaultCommandGroup,
    help="Embeddings as a file: placerec embed MANIFEST --model M --out FEATURES (new images appended), "
         "or placerec embed info FEATURES.")


app.add_typer(pretrain_app, name="pretrain")


app.add_typer(embed_app, name="embed")


app.add_typer(index_app, name="index")


app.add_typer(synth_app, name="synth")


odometry_app = _app(help="LiDAR odometry: a CNN on consecutive range images, ICP beside it.",
                           no_args_is_help=True)


app.add_typer(odometry_app, name="odometry")


log = logging.getLogger("placerec")


Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or info messages.")]
Rerun = Annotated[Optional[str], typer.Option(
    "--rerun", help="Record the run for the Rerun viewer (the [viz] extra): FILE.rrd (open it with rerun FILE.rrd), "
                    "spawn (start a viewer here) or a running viewer's rerun+http://HOST:PORT/proxy. The README "
                    "lists what is logged.")]


Overwrite = Annotated[bool, typer.Option(help="Replace an existing --out file (never an input of the command).")]


OverwriteRun = Annotated[bool, typer.Option(help="Start afresh over the earlier run in --out (default: refused, "
                                            "so a re-run does not replace a trained model unasked; --resume "
                                            "continues it).")]


Step = Annotated[Optional[int], typer.Option(
    hidden=True, help="Epochs between x0.1 learning-rate decays (default: none, constant; the seed decayed every 20 "
                      "of its 100 epochs, longer than a CPU-sized run; --preset full sets 20).")]


PresetOpt = Annotated[str, typer.Option(
    "--preset", help="Budget from placerec.training.presets: cpu (default), demo or full (the published settings); "
                     "explicit options override it.")]


Workers = Annotated[int, typer.Option(help="Image-decoding worker processes (0: in the main process); with "
                                           "--engine ray, model actors and index shards (0: one per CPU of the "
                                           "cluster).")]


EngineOpt = Annotated[str, typer.Option(
    "--engine", help="Where images are embedded (and an index is built in shards): local (this machine) or ray "
                     "(a Ray cluster; pip install -e \".[ray]\"; docs/toolbox.md: Past one machine).")]


RayAddress = Annotated[Optional[str], typer.Option(
    help="Ray cluster to run on (default: $RAY_ADDRESS, else a Ray started on this machine for the run); "
         "with --engine ray.")]


GpusPerWorker = Annotated[float, typer.Option(help="GPUs each Ray model actor holds (fractions share one); "
                                                   "with --engine ray.")]


Batch = Annotated[int, typer.Option("--batch", help="Images per forward pass.")]


Bf16 = Annotated[bool, typer.Option("--bf16/--fp32", help="--bf16 forces bf16 autocast. Without it, --backend "
                                    "auto still picks bf16 where it measured fastest with the same vectors; "
                                    "--backend onnx or torch keeps fp32.")]


TrainBf16 = Annotated[bool, typer.Option("--bf16/--fp32", help="bf16 autocast in training's forward passes (an "
                                         "explicit choice: faster only on CPUs with AVX-512 BF16 or AMX; warned "
                                         "about elsewhere).")]


Backend = Annotated[str, typer.Option(help="Inference backend: auto (the fastest of ONNX Runtime, torch fp32 and torch "
                                           "bf16 measured on this machine: placerec bench), onnx or torch.")]


NoCache = Annotated[bool, typer.Option("--no-cache", help="Do not read or write the embedding cache.")]


Features = Annotated[Optional[Path], typer.Option(
    help="Embeddings folder (placerec embed): reuse its vectors of unchanged images, embed and append the "
         "rest (it must be this embedder's; used instead of the cache).")]


SkipBad = Annotated[bool, typer.Option("--skip-bad", help="Warn about and skip bad rows/images.")]
Foxglove = Annotated[Optional[str], typer.Option(
    "--foxglove", help="Also send the run to Foxglove (the [foxglove] extra): FILE.mcap (Foxglove opens it), or "
                       "ws://HOST:PORT to serve it live (connect Foxglove there; ws://127.0.0.1:8765 is its default).")]
Every = Annotated[int, typer.Option(min=1, help="A video or camera: use every N-th frame.")]
Fps = Annotated[Optional[float], typer.Option(min=0.001, help="A video or camera: use F frames a second of its "
                                                              "clock (instead of --every).")]


K = Annotated[int, typer.Option("--k", min=1, help="Neighbours that vote.")]


UseSensors = Annotated[Optional[str], typer.Option(
    "--sensors", help="Sensor models and indexes: answer from only these of the model's sensors (comma list; "
                      "the others count as missing).")]


SearchParams = Annotated[Optional[str], typer.Option(
    help="Faiss search parameters of an approximate index, e.g. nprobe=32 or efSearch=256 (default: the "
         "index's tuned value).")]


Split = Annotated[Optional[str], typer.Option(help="Only manifest rows with this split (e.g. train, test).")]


Geometry = Annotated[Optional[str], typer.Option(
    help="Camera model and geometry: circle, catadioptric, frame, equirect or perspective (the circle detected), "
         "cx,cy,r_outer[,r_inner] in pixels, or MODEL:cx,cy,r_outer (default: camera.json beside the manifest, "
         "else detected, with the reason logged).")]


QueryGeometry = Annotated[Optional[str], typer.Option(
    "--geometry", help="Camera model and geometry of the query images: a model (circle, catadioptric, frame, "
                       "equirect, perspective), cx,cy,r_outer[,r_inner] in pixels or MODEL:cx,cy,r (default: "
                       "evaluate: camera.json beside the query manifest; then the geometry the index or "
                       "checkpoint recorded).")]


def user_errors(fn: Callable[..., None]) -> Callable[..., None]:
    """Turn a :class:`PlacerecError` into one line on stderr and exit status 1."""

    @functools.wraps(fn)
    def wrapper(*args: object, **kwargs: object) -> None:
        try:
            fn(*args, **kwargs)
        except PlacerecError as e:
            typer.echo(f"error: {one_line(config_source(str(e)))}", err=True)
            raise typer.Exit(2 if isinstance(e, OptionError) else 1) from None
        except BrokenPipeError:  # the reader went away (| head): not an error of ours
            quiet_stdout()
            raise typer.Exit(0) from None
        except OSError as e:
            typer.echo(f"error: {os_error_line(e)}", err=True)
            raise typer.Exit(1) from None

    return wrapper


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is now (tests and wrappers replace it)."""

    @property  # type: ignore[override]
    def stream(self):  # type: ignore[no-untyped-def]
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # type: ignore[no-untyped-def]
        pass


def setup(quiet: bool) -> None:
    """Progress bars and the placerec logger's level for this command; put back as they were when the
    command ends (a command run in-process, by a test or a wrapper, must not silence what runs next)."""
    root = logging.getLogger("placerec")
    ctx = get_current_context(silent=True)
    if ctx is not None:
        level, bars = root.level, progress.forced()

        def restore() -> None:
            root.setLevel(level)
            progress.set_enabled(bars)

        ctx.find_root().call_on_close(restore)
    progress.set_enabled(False if quiet else None)
    if not root.handlers:
        h = _StderrHandler()
        h.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
        root.addHandler(h)
    root.setLevel(logging.WARNING if quiet else logging.INFO)


def embed_options(workers: int, batch: int, bf16: bool, no_cache: bool, skip_bad: bool,  # type: ignore[no-untyped-def]
             backend: str = "auto", features: Path | None = None, engine: str = "local",
             ray_address: str | None = None, gpus_per_worker: float = 0.0):
    from placerec.core.engine import Engine
    from placerec.inference.features import default_cache_dir
    from placerec.inference.options import EmbedOptions

    # Engine and EmbedOptions validate every field, --engine and --backend included
    eng = Engine(engine, ray_address, (workers or None) if engine == "ray" else None, gpus_per_worker)
    return EmbedOptions(batch_size=batch, workers=workers, bf16=bf16,
                        cache_dir=None if no_cache else default_cache_dir(), skip_bad=skip_bad, backend=backend,
                        features=features, engine=eng)


def parse_geometry(spec: str | None):  # type: ignore[no-untyped-def]
    from placerec.data.omni import CameraGeometry

    return CameraGeometry.parse(spec) if spec else None


def echo_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    typer.echo("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        typer.echo("  ".join(str(x).ljust(w) for x, w in zip(r, widths)))


def given(**flags: bool) -> list[str]:
    """The options a user gave, spelt as on the command line: ``given(no_blur=True, k=False) == ["--no-blur"]``."""
    return ["--" + name.replace("_", "-") for name, on in flags.items() if on]


def or_default(value, default):  # type: ignore[no-untyped-def]
    """An explicit option (0 included, so that it is checked) over the preset's value."""
    return default if value is None else value


def quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so Python's exit-time flush stays silent."""
    import os

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass


# --------------------------------------------------------------------------- expert options from a file


CONFIG_TABLES = ("train", "adapt", "pretrain", "odometry.train")  # the commands that take --config


def config_option(section: str, *expert: str) -> Any:
    """The ``--config FILE`` option (``config: Annotated[Optional[list[Path]], config_option(...)] = None``) of
    a command whose ``expert`` options are hidden from ``--help``: FILE is TOML, and its ``[section]`` table
    (``odometry.train``: ``[odometry.train]``) gives their values, by the option's name (``max-yaw = 30``,
    ``lighting = false``). An option given on the command line wins; the file is named in any error about
    an option it set."""
    def read(ctx: typer.Context, value: Optional[list[Path]]) -> Optional[list[Path]]:
        if value and not ctx.resilient_parsing:
            if len(value) > 1:
                raise OptionError(f"--config given {len(value)} times ({', '.join(map(str, value))}): one file "
                                  "holds the tables of every command; give one")
            values = read_config(value[0], section, ctx, expert)
            ctx.default_map = {**(ctx.default_map or {}), **values}
            ctx.meta["placerec.config"] = (value[0], sorted(values))
        return value

    return typer.Option(
        "--config", is_eager=True, callback=read, metavar="FILE",
        help=f"Expert options from a TOML file's [{section}] table, by name ({_dashed(expert)}: not listed here; "
             "also on the command line, as --NAME or --no-NAME for a switch, which wins); docs/REFERENCE.md, "
             "'Expert options', lists their types and defaults.")


def read_config(path: Path, section: str, ctx: Any, expert: tuple[str, ...]) -> dict[str, Any]:
    """The values of ``path``'s ``[section]`` table, checked against the command's expert options and
    converted as their command-line values would be; a bad file is one line naming it and the fix."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10: its backport, a dependency there
        import tomli as tomllib

    listed = _dashed(expert)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8-sig"))  # a byte-order mark is fine
    except OSError as e:
        raise OptionError(f"--config: {os_error_line(e)}") from None
    except UnicodeDecodeError:
        raise OptionError(f"--config {path}: not UTF-8 text; save it as UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise OptionError(f"--config {path}: not a TOML file ({one_line(str(e))}); write NAME = VALUE lines "
                          f"under [{section}]") from None
    tables = []
    for key, value in data.items():  # [odometry.train] is a table inside [odometry]
        tables += [f"{key}.{sub}" for sub in value] if key == "odometry" and isinstance(value, dict) else [key]
    unknown = sorted(t for t in tables if t not in CONFIG_TABLES)
    if unknown:
        raise OptionError(f"--config {path}: no command reads [{unknown[0]}] (the tables: "
                          f"{', '.join(f'[{t}]' for t in CONFIG_TABLES)})")
    table: Any = data
    for key in section.split("."):
        table = table.get(key) if isinstance(table, dict) else None
    if not isinstance(table, dict):
        raise OptionError(f"--config {path}: no [{section}] table (the expert options of this command go there: "
                          f"{listed})")
    if not table:
        raise OptionError(f"--config {path}: [{section}] is empty; set some of {listed}, or drop --config")
    params = {p.name: p for p in ctx.command.params}
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = key.replace("-", "_")
        if name in out:
            raise OptionError(f"--config {path}: [{section}] sets {key.replace('_', '-')} twice (as - and _); "
                              "keep one")
        if name not in expert:
            other = " (an option of the command line: pass it there)" if name in params else ""
            raise OptionError(f"--config {path}: [{section}] sets {key}, not an expert option of this "
                              f"command{other}; its expert options: {listed}")
        if getattr(params[name], "is_flag", False) and not isinstance(value, bool):
            raise OptionError(f"--config {path}: [{section}] {key} = {value!r}: a switch; write true or false")
        try:
            out[name] = params[name].process_value(ctx, value)
        except Exception as e:  # click's BadParameter, or a TOML table where a number belongs
            raise OptionError(f"--config {path}: [{section}] {key} = {value!r}: {one_line(str(e))}") from None
    return out


def _dashed(names: tuple[str, ...]) -> str:
    """Option names as the command line spells them: ``max-yaw, lighting``."""
    return ", ".join(n.replace("_", "-") for n in names)


def config_source(message: str) -> str:
    """``message`` (an error of the running command) with the --config file named where the message is
    about an option that file set."""
    ctx = get_current_context(silent=True)
    found = ctx.meta.get("placerec.config") if ctx is not None else None
    if ctx is None or not found:
        return message
    path, names = found
    named = [n for n in names if f"--{n.replace('_', '-')}" in message
             and getattr(ctx.get_parameter_source(n), "name", "") == "DEFAULT_MAP"]  # not typed on the command line
    return f"{message} (--{named[0].replace('_', '-')} is set in --config {path})" if named else message
