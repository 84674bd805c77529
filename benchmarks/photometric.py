"""Photometric preprocessing (issue #32 part 1): which ``--photometric`` treatment of the inputs
keeps recall when the light changes, measured on two kinds of data that need it.

1. **The hard split** of the built-in warehouse (robot revisits: queries between the reference poses,
   at any heading, on other days with lights off and auto-exposure changes), as rendered, and with
   its query images degraded as a camera would see them (:func:`degrade`, :data:`DEGRADE`): ``dim``
   (gain 0.6, gamma 1.2, contrast 0.7, noise 3 grey levels, JPEG 80), ``dark`` (gain 0.35, gamma 1.4,
   contrast halved, noise 5, JPEG 70) and ``bright`` (gain 1.6, contrast 1.3, noise 3, JPEG 85).
   Positives within 1 m.
2. **Real images**: the real photographs at hand (two fisheye frames, the catadioptric lab image and a
   photo), each cut into overlapping windows (128 px at a stride of 64 px of the image resized to 512
   px on its long side): every window is a place. Queries: every window moved by 16 px, as it is
   (``clean``, JPEG 95) and degraded the same three ways. A query is right when its
   nearest reference is its own window. A check that recall survives dimming on real textures, not a
   place-recognition benchmark.

Every table has the untrained control (a random ResNet18): a treatment that only helps it is no help.

    python benchmarks/photometric.py --data /tmp/b/wh --out /tmp/b/photometric
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REAL = [ROOT / "tests/data/fisheye_fau.jpg", ROOT.parent / "shared/data/fisheye/fisheye_fau_horizontal.jpg",
        ROOT / "tests/data/mirror_lab.jpg", ROOT / "tests/data/chelsea.jpg"]
VARIANTS = ["model", "imagenet", "standardise", "clahe", "gamma", "clahe+imagenet", "gamma+standardise"]
DEGRADE = {"dim": dict(gain=0.6, gamma=1.2, contrast=0.7, noise=3.0, jpeg=80),
           "dark": dict(gain=0.35, gamma=1.4, contrast=0.5, noise=5.0, jpeg=70),
           "bright": dict(gain=1.6, gamma=1.0, contrast=1.3, noise=3.0, jpeg=85),
           "clean": dict(gain=1.0, gamma=1.0, contrast=1.0, noise=0.0, jpeg=95)}


def degrade(img: np.ndarray, rng: np.random.Generator, gain: float, gamma: float, contrast: float, noise: float,
            jpeg: int) -> np.ndarray:
    """A camera's photometric failings on a BGR uint8 image: exposure gain, a gamma, contrast about
    the mean, Gaussian sensor noise and JPEG compression; pure black (a mask) stays black."""
    x = img.astype(np.float32) / 255.0
    mask = img.max(axis=2, keepdims=True) > 0
    x = np.clip(x * gain, 0, 1) ** gamma
    m = x[mask[:, :, 0]].mean() if mask.any() else x.mean()
    x = m + contrast * (x - m)
    x = x * 255.0 + rng.normal(0, noise, x.shape)
    out = np.where(mask, np.clip(x, 1, 255), 0).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def degraded_queries(data: Path, out: Path, kind: str) -> Path:
    """A manifest of the held-out queries of ``data`` with degraded copies of their images."""
    m = read_manifest(data / "manifest.csv").split("test")
    folder = out / f"queries_{kind}"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(5)
    rows = []
    for row, f in zip(m.rows, m.files):
        dst = folder / f"{Path(str(row['path'])).parent.name}_{f.name}"
        if not dst.is_file():
            cv2.imwrite(str(dst), degrade(cv2.imread(str(f)), rng, **DEGRADE[kind]))
        rows.append({**row, "path": dst.name})
    man = folder / "manifest.csv"
    with man.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (folder / "camera.json").write_bytes((data / "camera.json").read_bytes())
    return man


def real_places(out: Path) -> tuple[Path, dict[str, Path]]:
    """References (one window = one place) and degraded, shifted queries from the real images."""
    ref_dir, rows, queries = out / "real" / "refs", [], {k: [] for k in DEGRADE}
    ref_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(11)
    win, stride, shift = 128, 64, 16
    for src in REAL:
        img = cv2.imread(str(src))
        if img is None:
            continue
        s = 512 / max(img.shape[:2])
        img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        h, w = img.shape[:2]
        for y in range(0, h - win - shift + 1, stride):
            for x in range(0, w - win - shift + 1, stride):
                name = f"{src.stem}_{y:03d}_{x:03d}.jpg"
                cv2.imwrite(str(ref_dir / name), img[y:y + win, x:x + win])
                rows.append({"path": name, "section": name[:-4]})
                for kind in DEGRADE:
                    d = out / "real" / f"queries_{kind}"
                    d.mkdir(exist_ok=True)
                    q = degrade(img[y + shift:y + shift + win, x + shift:x + shift + win], rng, **DEGRADE[kind])
                    cv2.imwrite(str(d / name), q)
                    queries[kind].append({"path": name, "section": name[:-4]})
    mans = {}
    for folder, rs in [(ref_dir, rows)] + [(out / "real" / f"queries_{k}", v) for k, v in queries.items()]:
        with (folder / "manifest.csv").open("w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=["path", "section"])
            wr.writeheader()
            wr.writerows(rs)
        mans[folder.name] = folder / "manifest.csv"
    return mans.pop("refs"), mans


def run(refs: Path, queries: dict[str, Path], out: Path, input_size: int, label: str, positives: str,
        split: str | None, geometry: object = None, pooling: str = "gem") -> list[dict[str, object]]:
    from placerec.data.omni import CameraGeometry

    geo = CameraGeometry.parse(geometry) if isinstance(geometry, str) else None
    opts = EmbedOptions(workers=2, cache_dir=None)
    rows = []
    for model, weights, spec in [("resnet18", "random", "model")] + [("efficientnet_lite0", None, v) for v in VARIANTS]:
        idx = out / f"index_{model}_{spec}"
        build_index(refs, idx, model=model, weights=weights, input_size=input_size, pooling=pooling, photometric=spec,
                    split=split, label=label, options=opts, geometry=geo, overwrite=True)
        row: dict[str, object] = {"model": model if weights is None else f"{model} ({weights}: untrained control)",
                                  "photometric": spec}
        for name, q in queries.items():
            rep = evaluate_index(idx, q, positives=positives, k=5, options=opts, latency_samples=2,
                                 split="test" if split else None, **({"geometry": geo} if geo else {}))
            rad = rep.get("recall_radius") or {}
            row[name] = rad["1"]["1"] if positives.startswith("radius") and "1" in rad else rep["recall"]["1"]
        print(row, flush=True)
        rows.append(row)
    return rows


def table(rows: list[dict[str, object]], cols: list[str]) -> str:
    head = "| model | --photometric | " + " | ".join(cols) + " |\n|---|---|" + "---|" * len(cols) + "\n"
    return head + "".join(f"| {r['model']} | {r['photometric']} | "
                          + " | ".join(f"{100 * float(r[c]):.1f}%" for c in cols) + " |\n" for r in rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a rendered warehouse (placerec synth warehouse)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/photometric"))
    ap.add_argument("--input", type=int, default=64, help="network input side (the demo's 64)")
    ap.add_argument("--pooling", default="gem", help="gem (index build's default) or avg")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    wh_q = {"as rendered": args.data / "manifest.csv",
            **{f"{k} queries": degraded_queries(args.data, args.out, k) for k in DEGRADE if k != "clean"}}
    wh = run(args.data / "manifest.csv", wh_q, args.out / "wh", args.input, "cell", "radius:1", "train",
             pooling=args.pooling)
    refs, real_q = real_places(args.out)
    real = run(refs, {k.replace("queries_", ""): v for k, v in real_q.items()}, args.out / "real", args.input,
               "section", "section", None, "perspective", args.pooling)
    n_real = len(read_manifest(refs))
    md = ("Warehouse hard split (recall@1 within 1 m, 657 queries; index of the 8 training sweeps):\n\n"
          + table(wh, list(wh_q)) + f"\nReal images ({n_real} windows of 4 real photographs; recall@1 of the own "
          "window, queries shifted by 1/8 of a window and degraded):\n\n" + table(real, list(DEGRADE)))
    write("photometric", {"machine": machine(), "command": " ".join(sys.argv), "warehouse": wh, "real": real,
                          "real_places": n_real, "degrade": DEGRADE}, md)


if __name__ == "__main__":
    main()
