"""Camera geometry of a data set: explicit, ``camera.json`` beside the manifest, or detected.

One rule for every stage (build, add, evaluate, train, pretrain): :func:`camera_json` says where a
data set's ``camera.json`` belongs and :func:`resolve_geometry` decides which geometry applies.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import Manifest
from placerec.data.omni import EQUIRECT_ASPECT, CameraGeometry, ModelOnly, detect_camera, load_camera_json, read_image

log = logging.getLogger(__name__)


def camera_json(manifest: Manifest) -> Path:
    """Where a data set's ``camera.json`` belongs: beside the manifest CSV, or in the image folder."""
    folder = manifest.source if manifest.source.is_dir() else manifest.source.parent
    return folder / "camera.json"


def resolve_geometry(manifest: Manifest, explicit: CameraGeometry | None = None, n_probe: int = 5,
                     skip_bad: bool = False) -> CameraGeometry:
    """The camera geometry of a data set: explicit, else ``camera.json`` beside the manifest
    (in the folder, for an image folder), else detected.

    Detection (:func:`placerec.data.omni.detect_camera`) reads images spread over the manifest until
    ``n_probe`` are readable, keeps those of the most common frame size (one odd image cannot
    redefine the camera), takes the model more than half of them show (none does: each image is read as an
    ordinary photo, ``perspective``, with a warning) and the median circle, and logs what it picked and why.
    An explicit model without numbers (``--geometry frame``) fixes the model and detects the rest. An
    unreadable image, or one whose circle cannot be found, stops with an error naming it, or with
    ``skip_bad`` is skipped with a warning.
    """
    forced, turn = None, ""
    cam = camera_json(manifest)
    from_json = explicit is None and cam.is_file()
    if from_json:
        explicit = load_camera_json(cam)  # a model (and yaw) alone is measured like --geometry MODEL
    if isinstance(explicit, ModelOnly):
        forced, turn, explicit = explicit.model, explicit.turn, None
    if explicit is not None:
        return explicit if from_json else _fit_to_frame(explicit, manifest)
    found, reasons = _probe(manifest, forced, n_probe, skip_bad)
    sizes = Counter((g.width, g.height) for g in found)
    (w, h), _ = sizes.most_common(1)[0]
    same = [k for k, g in enumerate(found) if (g.width, g.height) == (w, h)]
    models = Counter(found[k].model for k in same)
    model, votes = models.most_common(1)[0]
    if model != "perspective" and 2 * votes <= len(same):  # no camera most images show: read them whole
        log.warning("the probed images disagree on the camera (%s): each is read as an ordinary photo, the whole "
                    "frame resized (perspective); if they are one lens, pass --geometry MODEL or a camera.json",
                    ", ".join(f"{m} on {n}" for m, n in models.most_common()))
        model, votes = "perspective", models.get("perspective", 0)
    if len(sizes) > 1 and model in ("equirect", "perspective"):  # the whole frame is resized: any size will do
        log.info("probed images have %d frame sizes; each %s frame is resized whole, so that is fine", len(sizes),
                 model)
    elif len(sizes) > 1:
        log.warning("probed images have %d frame sizes; using the most common among the %d probed, %dx%d",
                    len(sizes), len(found), w, h)
    picked = [k for k in same if found[k].model == model]
    if model in ("equirect", "perspective"):
        geo = CameraGeometry.whole_frame(model, w, h)
    else:
        circles = np.array([[found[k].cx, found[k].cy, found[k].r_outer, found[k].r_inner] for k in picked])
        med = np.median(circles, axis=0)
        spread = float(np.abs(circles[:, :3] - med[:3]).max())
        if spread > 0.03 * med[2]:
            log.warning("the probed images' circles disagree by up to %.0f px (radius %.0f): the median is used; if "
                        "they are different cameras, index them apart, else pass --geometry cx,cy,r or a camera.json",
                        spread, med[2])
        geo = CameraGeometry(cx=float(med[0]), cy=float(med[1]), r_outer=float(med[2]),
                             r_inner=float(med[3]) if model != "circle" else 0.0, width=w, height=h, model=model)
    if forced == "equirect" and not EQUIRECT_ASPECT[0] <= w / h <= EQUIRECT_ASPECT[1]:
        log.warning("--geometry equirect on %dx%d frames: a 360-degree panorama is 2:1; its yaw (a circular shift) "
                    "will be wrong for these", w, h)
    if forced == "catadioptric" and geo.r_inner <= 0:
        log.warning("--geometry catadioptric: no camera reflection (dark centre) found on these images; the inner "
                    "radius is 0 (give it: --geometry catadioptric:cx,cy,r_outer,r_inner)")
    if turn:
        geo = replace(geo, turn=turn)  # checked against the model when camera.json was read
    log.info("camera: %s, %s on %d of %d image(s) (%s; %s)%s%s", geo.describe(),
             "measured" if forced else "detected", votes, len(same),
             reasons[picked[0]] if picked else "the probed images disagreed", geo.yaw_reason(),
             f"; the others looked like {', '.join(sorted(set(models) - {model}))}" if len(models) > 1 else "",
             "" if forced else "; --geometry MODEL or camera.json overrides it")
    return geo


def _probe(manifest: Manifest, forced: str | None, n_probe: int,
           skip_bad: bool) -> tuple[list[CameraGeometry], list[str]]:
    """Detect the camera on up to ``n_probe`` readable images spread over the manifest, with each one's reason."""
    n = len(manifest)
    order = list(dict.fromkeys(np.linspace(0, n - 1, min(n, 4 * n_probe)).round().astype(int).tolist()))
    order = order[::4] + [i for i in order if i not in order[::4]]  # spread first, then fill in
    found: list[CameraGeometry] = []
    reasons: list[str] = []
    for i in order:
        if len(found) >= n_probe:
            break
        try:
            geo, why = detect_camera(read_image(manifest.files[i]), forced)
            found.append(geo)
            reasons.append(why)
        except PlacerecError as e:
            msg = f"{manifest.where(i)}: {str(e).split(': ', 1)[-1].split(';')[0]}"
            if not skip_bad:
                raise PlacerecError(f"{msg} (while detecting the camera geometry); fix or remove the image, pass "
                                    "--geometry, add a camera.json beside the manifest, or --skip-bad") from None
            log.warning("%s (skipped for geometry detection)", msg)
    if not found:
        raise PlacerecError(f"{manifest.source}: no readable image to detect the camera geometry from; "
                            "check the images or pass --geometry")
    return found, reasons


def _fit_to_frame(geo: CameraGeometry, manifest: Manifest) -> CameraGeometry:
    """An explicit geometry checked against the first readable image: its centre must lie in the frame
    and the circle must overlap it. Frame size is filled in where the geometry has none."""
    for i in range(min(len(manifest), 5)):
        try:
            img = read_image(manifest.files[i])
        except PlacerecError:
            continue
        h, w = img.shape[:2]
        if not (0 <= geo.cx < w and 0 <= geo.cy < h) or geo.r_outer < 4:
            raise OptionError(f"--geometry {geo.cx:g},{geo.cy:g},{geo.r_outer:g}: the circle's centre must lie inside "
                              f"the {w}x{h} frame of {manifest.files[i].name} and its radius be >= 4 pixels")
        if not geo.width or not geo.height:
            geo = replace(geo, width=w, height=h)
        return geo
    return geo


def complete(geo: CameraGeometry, files: list[Path]) -> CameraGeometry:
    """``geo`` itself, or for a model without numbers (``--geometry frame`` at query time) the
    geometry detected on ``files`` with that model."""
    if not isinstance(geo, ModelOnly):
        return geo
    probe = Manifest(source=files[0].parent if files else Path("."), columns=["path"],
                     rows=[{"path": str(f)} for f in files], files=list(files), line_numbers=[])
    return resolve_geometry(probe, geo)
