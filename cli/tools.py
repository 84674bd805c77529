"""``placerec bench``, ``export`` and ``demo``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core

from placerec.cli.common import Quiet, Workers, app, echo_table, embed_options, setup, user_errors
from placerec.core.errors import OptionError
from placerec.core.io import dumps


@app.command("bench")
@user_errors
def bench_cmd(
    model: Annotated[str, typer.Argument(help="An index directory, a placerec checkpoint or a model name.")
                     ] = "efficientnet_lite0",
    size: Annotated[Optional[int], typer.Option(help="Input side for a model name (default: its own).")] = None,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Probe batch (at most 8 images are timed).")] = 8,
    as_json: Annotated[bool, typer.Option("--json", help="The measurement as JSON.")] = False,
    quiet: Quiet = False,
) -> None:
    """Time the inference backends for MODEL on this machine (ONNX Runtime fp32, torch fp32, torch bf16 where
    the CPU has bf16 units), check each against torch fp32, and cache the fastest that matches: the one
    --backend auto uses from then on."""
    setup(quiet or as_json)
    from placerec.inference.backends import choose
    from placerec.models.embedder import load_model, load_recorded_model

    p = Path(model)
    int8_note = ""
    if p.is_dir():
        from placerec.index.store import STAGE_META, PlaceIndex
        from placerec.inference.quantize import INT8_FILE

        idx = PlaceIndex.load(p, require=STAGE_META)
        m = load_recorded_model(idx.meta["model"], str(p))
        q = (idx.meta.get("backend") or {}).get("int8") or {}
        if INT8_FILE in idx.attachments:
            int8_note = (f"\n{p} runs its int8 embedder ({INT8_FILE}: {q.get('ms_per_image_int8', float('nan')):.2f} "
                         "ms/image at build, batch 8), not the fp32 choice above")
    else:
        m = load_model(model, input_size=size)
    if p.is_dir() and size is not None:
        raise OptionError("--size applies to a model name; an index's embedder has its own input size")
    c = choose(m, embed_options(0, batch, False, False, False, "auto"), remeasure=True)
    if as_json:
        from dataclasses import asdict

        typer.echo(dumps({"model": m.source, "input_size": m.config.input_size, **asdict(c)}))
        return
    rows = [[n, f"{c.ms_per_image[n]:.2f}", f"{c.cosine[n]:.5f}", "chosen" if n == c.name else
             ("vectors differ" if c.cosine[n] < 0.999 else "")] for n in sorted(c.ms_per_image)]
    echo_table(rows, ["backend", "ms/image", "cosine to fp32 (min)", ""])
    cached = "cached for this machine" if c.source == "measured" else "NOT cached: the cache folder is not writable"
    typer.echo(f"auto for {m.source}: {c.name} (input {m.config.input_size} px, probe batch {min(8, batch)}; "
               f"{cached}){int8_note}")


@app.command("export")
@user_errors
def export(
    checkpoint: Annotated[str, typer.Argument(help="A placerec checkpoint or a model name.")],
    onnx: Annotated[Path, typer.Option("--onnx", help="ONNX file to write: a new file, or (with --overwrite) an "
                                        "earlier placerec export.")],
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier placerec ONNX export at --onnx.")] = False,
) -> None:
    """Export an embedder to ONNX (opset 17, dynamic batch) and check it against torch.

    Input ``images`` [N, 3, S, S] float32 (RGB, normalised with the checkpoint's mean/std, masked),
    output ``embeddings`` [N, D] (L2-normalised). The checkpoint's config and digest are stored in
    the model's metadata.
    """
    setup(True)
    from placerec.core.outputs import ONNX, claim, path_inputs
    from placerec.inference import onnx_backend
    from placerec.models.embedder import load_model

    claim(onnx, ONNX, path_inputs(checkpoint), overwrite, option="--onnx")
    model = load_model(checkpoint)
    onnx_backend.export_onnx(model, onnx)
    side = model.config.input_size
    msg = f"{onnx}: input images [N, 3, {side}, {side}], output embeddings [N, {model.embedder.dim}]"
    if onnx_backend.available():
        diff = onnx_backend.check_parity(model, onnx)
        msg += f"; ONNX Runtime vs torch max abs difference {diff:.2e}"
    typer.echo(msg)


@app.command("demo")
@user_errors
def demo(
    out: Annotated[Path, typer.Option("--out", help="Folder for the data, models, indexes and report.")
                   ] = Path("placerec-demo"),
    full: Annotated[bool, typer.Option(help="The published settings (224 px, 100 epochs): hours on a CPU.")
                    ] = False,
    workers: Workers = 2, quiet: Quiet = False,
) -> None:
    """Synthetic warehouse -> radial-patch pretraining -> embedding -> index -> evaluation, with a summary."""
    setup(quiet)
    from placerec.apps.demo import run_demo, summary_table

    summary = run_demo(out, full=full, workers=workers)
    typer.echo(summary_table(summary["results"]))
    typer.echo(f"\nreport: {out / 'summary.md'}")
