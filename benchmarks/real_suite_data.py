"""Builds the real development suite (issue #41) from public GitHub repositories: one folder per set,
each a placerec manifest (``manifest.csv``, paths relative to it) with the runs the benchmark scores.

Nothing is shipped: the images stay under the licences of their repositories, and this script copies
them out of a local git copy of each (``--sources DIR`` holding ``OWNER+NAME`` git directories, as the
session's ``fetch`` leaves them, or plain clones; a missing one is cloned from GitHub, blobless). Every
file is read with ``git cat-file`` at a named commit, so the suite is the same wherever it is built.

| set | source (commit) | what | references | queries | positives |
|---|---|---|---|---|---|
| ``nordland`` | TimQuelch/seqslam ``datasets/nordland_trimmed`` | a train's front camera, 64x32, summer -> winter | every 4th summer frame (blank frames left out) | the same frames in winter | the same frame (``section``) |
| ``gardens`` | NickTrinh/VPR_Tutorial ``images/MatchingTriplets`` | 11 places x 3 images (day, day, night; several campuses) | 3 folds: image *f* of each place | the other two | the same place |
| ``rooms`` | spokucinski/PanoDet (545492e) ``Dataset_Exporter/data/sample`` | 22 Matterport equirect panoramas of one flat, room labels (CVAT tags) | 2 folds: half of each room's panoramas | the other half | the same room |
| ``street`` | faiazhossain/street-view (0535644) ``public/extracted_frames`` | 100 GoPro MAX 360 frames of a walk out and back, GPS | the outward frames (0-52) | the return frames 57-99 (after the turn) with a reference within 15 m | within 15 m |
| ``ietower`` | JSebastianIEU/ie-tower-visual-place-recognition ``data/processed_frames`` (MIT) | phone video frames (1 fps) of 125 walkthroughs on 25 floors of one tower | frames 0-4 of every 10 of a walk | frame 7 of every 10: 3 s of walking from the nearest reference (the repository's own split takes queries from the gallery's walks) | the same floor |
| ``ietower_floors`` | the same | the same frames, a split close to the repository's | each walk's first 60%, every 2nd frame | its last 25%, every 2nd frame | the same floor |

The warehouse is rendered by the benchmark itself (``placerec synth warehouse``).

    python benchmarks/real_suite_data.py --sources /work/.mirror --out /work/suite
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import subprocess
import xml.etree.ElementTree as ET
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

SOURCES = {
    "nordland": ("TimQuelch/seqslam", "38311ac"),
    "gardens": ("NickTrinh/VPR_Tutorial", "8c185c0"),
    "rooms": ("spokucinski/PanoDet", "545492ed81051f1ff82c4f8750d30c86ee5dbefb"),
    "street": ("faiazhossain/street-view", "0535644"),
    "ietower": ("JSebastianIEU/ie-tower-visual-place-recognition", "ea8bdfa"),
    "ietower_floors": ("JSebastianIEU/ie-tower-visual-place-recognition", "ea8bdfa"),
}
EQUIRECT_WIDTH = 1024  # the 360-degree sets are stored at 1024x512: the network sees 224 px anyway


class Repo:
    """Files of one repository at one commit, read with ``git cat-file`` (no work tree needed)."""

    def __init__(self, sources: Path, name: str, commit: str) -> None:
        local = sources / name.replace("/", "+")
        for cand in (local / "repo" / ".git", local / "repo", local / ".git", local):
            if (cand / "objects").is_dir():
                self.git = cand
                break
        else:
            local.mkdir(parents=True, exist_ok=True)
            subprocess.run(["git", "clone", "--bare", "--filter=blob:none", f"https://github.com/{name}", str(local)],
                           check=True)
            self.git = local
        self.commit = subprocess.run(["git", f"--git-dir={self.git}", "rev-parse", commit], check=True,
                                     capture_output=True, text=True).stdout.strip()

    def ls(self, folder: str) -> list[tuple[str, str]]:
        """``(blob sha, path)`` of every file under ``folder``, in path order."""
        out = subprocess.run(["git", f"--git-dir={self.git}", "ls-tree", "-r", self.commit, folder], check=True,
                             capture_output=True, text=True).stdout
        rows = [line.split("\t", 1) for line in out.splitlines()]
        return sorted(((meta.split()[2], path) for meta, path in rows), key=lambda r: r[1])

    def read(self, path: str) -> bytes:
        return subprocess.run(["git", f"--git-dir={self.git}", "cat-file", "blob", f"{self.commit}:{path}"],
                              check=True, capture_output=True).stdout


def _decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not an image")
    return img


def _write_manifest(folder: Path, rows: list[dict[str, object]], runs: list[dict[str, object]], about: str) -> None:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(folder / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, cols)
        w.writeheader()
        w.writerows(rows)
    (folder / "suite.json").write_text(json.dumps({"about": about, "runs": runs}, indent=2) + "\n")


def nordland(repo: Repo, out: Path, every: int = 4) -> None:
    blobs = {s: dict((Path(p).name, b) for b, p in repo.ls(f"datasets/nordland_trimmed/{s}")) for s in
             ("summer", "winter")}
    counts: dict[str, int] = defaultdict(int)
    for season in blobs.values():
        for b in season.values():
            counts[b] += 1
    # a blob seen twice is a blank or frozen frame (a tunnel, the train standing): no place in it
    names = sorted(n for n in blobs["summer"] if n in blobs["winter"] and counts[blobs["summer"][n]] == 1
                   and counts[blobs["winter"][n]] == 1)[::every]
    rows = []
    for season, split in (("summer", "ref"), ("winter", "query")):
        (out / season).mkdir(parents=True, exist_ok=True)
        for n in names:
            (out / season / n).write_bytes(repo.read(f"datasets/nordland_trimmed/{season}/{n}"))
            rows.append({"path": f"{season}/{n}", "split": split, "section": Path(n).stem})
    _write_manifest(out, rows, [{"references": "ref", "queries": "query", "positives": "section"}],
                    f"Nordland summer -> winter, every {every}th of the trimmed frames, {len(names)} places")


def gardens(repo: Repo, out: Path) -> None:
    rows = []
    for _, path in repo.ls("images/MatchingTriplets"):
        m = re.match(r"images/MatchingTriplets/p(\d+)/i(\d)/(.+\.jpg)$", path, re.I)
        if not m:
            continue
        dest = Path(f"p{int(m[1]):02d}_i{m[2]}.jpg")
        (out / dest).write_bytes(repo.read(path))
        rows.append({"path": str(dest), "split": f"f{m[2]}", "section": f"p{int(m[1]):02d}"})
    runs = [{"references": f"f{f}", "queries": [f"f{g}" for g in range(3) if g != f], "positives": "section"}
            for f in range(3)]
    _write_manifest(out, rows, runs, f"GardensPoint-style triplets: {len(rows) // 3} places x 3, three folds")


def rooms(repo: Repo, out: Path) -> None:
    base = "Dataset_Exporter/data/sample/ApartmentAirB&B"
    tree = ET.fromstring(repo.read(f"{base}/annotations.xml"))
    labels = {img.get("name"): img.find("tag").get("label") for img in tree.iter("image")
              if img.find("tag") is not None}
    seen: dict[str, int] = defaultdict(int)
    rows = []
    for name in sorted(labels):
        room = labels[name]
        img = _decode(repo.read(f"{base}/images/{name}"))
        img = cv2.resize(img, (EQUIRECT_WIDTH, EQUIRECT_WIDTH // 2), interpolation=cv2.INTER_AREA)
        dest = f"{name.split('-')[-1][:12]}.jpg"
        cv2.imwrite(str(out / dest), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
        rows.append({"path": dest, "split": "ab"[seen[room] % 2], "section": room.lower().replace(" ", "_")})
        seen[room] += 1
    _write_manifest(out, rows, [{"references": "a", "queries": "b", "positives": "section"},
                                {"references": "b", "queries": "a", "positives": "section"}],
                    f"{len(rows)} equirect panoramas of one flat, {len(seen)} rooms, two folds (rooms seen once are "
                    "references only)")


def street(repo: Repo, out: Path, radius: float = 15.0, turn: int = 53, back: int = 57) -> None:
    feats = json.loads(repo.read("js-version/data/Images_Data.json"))["features"]
    lon0, lat0 = feats[0]["geometry"]["coordinates"]
    pts = []
    for f in feats:
        lon, lat = f["geometry"]["coordinates"]
        pts.append((f["properties"]["id"], (lon - lon0) * 111320 * math.cos(math.radians(lat0)),
                    (lat - lat0) * 110540))
    refs = np.array([(x, y) for _, x, y in pts[:turn]])
    rows = []
    for i, (name, x, y) in enumerate(pts):
        if turn <= i < back or (i >= back and np.hypot(*(refs - (x, y)).T).min() > radius):
            continue
        img = _decode(repo.read(f"public/extracted_frames/{name}.JPG"))
        img = cv2.resize(img, (EQUIRECT_WIDTH, EQUIRECT_WIDTH // 2), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out / f"{name}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
        rows.append({"path": f"{name}.jpg", "split": "ref" if i < turn else "query", "x": f"{x:.2f}",
                     "y": f"{y:.2f}"})
    _write_manifest(out, rows, [{"references": "ref", "queries": "query", "positives": f"radius:{radius:g}"}],
                    f"a 360-degree walk out and back: {turn} outward frames, the return's frames within {radius:g} m")


def ietower(repo: Repo, out: Path, block: int = 10, refs: int = 5, query: int = 7) -> None:
    # frames are 1 s apart: a query is 3 s of walking from its nearest reference
    rows, runs, walks = _ietower_frames(repo, out, lambda i, _: "ref" if i % block < refs
                                        else "query" if i % block == query else None)
    _write_manifest(out, rows, runs, f"IE Tower phone frames (1 fps), {walks} walkthroughs on 25 floors: in each block of "
                    f"{block} frames of a walk the first {refs} are references and frame {query} a query, "
                    f"{query - refs + 1} s of walking from the nearest reference")


def ietower_floors(repo: Repo, out: Path, every: int = 2, refs: float = 0.6, queries: float = 0.75) -> None:
    """The report's harder IE Tower split (close to the repository's own): each walk's first 60% are references
    and its last 25% queries, every 2nd frame, so a query is a later stretch of a walk the gallery holds."""
    def split(i: int, n: int) -> str | None:
        if i % every:
            return None
        return "ref" if i < math.ceil(refs * n) else "query" if i >= math.ceil(queries * n) else None

    rows, runs, walks = _ietower_frames(repo, out, split)
    _write_manifest(out, rows, runs, f"IE Tower phone frames, {walks} walkthroughs on 25 floors: each walk's first "
                    f"{refs:.0%} are references, its last {1 - queries:.0%} queries, every {every}nd frame")


def _ietower_frames(repo: Repo, out: Path, split_of: Callable[[int, int], str | None]
                    ) -> tuple[list[dict[str, str]], list[dict[str, str]], int]:
    """Copy the frames that ``split_of(i, n)`` (frame ``i`` of a walk of ``n``) puts in a split: (manifest rows,
    the runs, the number of walks)."""
    walks = _walks(repo)
    rows = []
    for walk, frames in sorted(walks.items()):
        for i, r in enumerate(frames):
            split = split_of(i, len(frames))
            if split is None:
                continue
            dest = Path(r["image_path"]).name
            (out / dest).write_bytes(repo.read(f"data/{r['image_path']}"))
            rows.append({"path": dest, "split": split, "section": r["label"], "walk": walk})
    return rows, [{"references": "ref", "queries": "query", "positives": "section"}], len(walks)


def _walks(repo: Repo) -> dict[str, list[dict[str, str]]]:
    """The IE Tower's frames by walkthrough, in order."""
    meta = list(csv.DictReader(repo.read("data/metadata/dataset.csv").decode().splitlines()))
    walks: dict[str, list[dict[str, str]]] = defaultdict(list)
    for r in meta:
        walks[re.sub(r"_frame_\d+\.jpg$", "", Path(r["image_path"]).name)].append(r)
    for frames in walks.values():
        frames.sort(key=lambda r: r["image_path"])
    return walks


BUILDERS = {"nordland": nordland, "gardens": gardens, "rooms": rooms, "street": street, "ietower": ietower,
            "ietower_floors": ietower_floors}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sources", type=Path, required=True, help="folder of OWNER+NAME git copies (cloned if missing)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sets", default=",".join(BUILDERS))
    args = ap.parse_args()
    for name in args.sets.split(","):
        folder = args.out / name
        if (folder / "suite.json").is_file():
            print(f"{folder}: already built")
            continue
        folder.mkdir(parents=True, exist_ok=True)
        repo_name, commit = SOURCES[name]
        BUILDERS[name](Repo(args.sources, repo_name, commit), folder)
        print(f"{folder}: {json.loads((folder / 'suite.json').read_text())['about']}")


if __name__ == "__main__":
    main()
