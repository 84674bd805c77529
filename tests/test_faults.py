"""Faults a user's machine produces: worker processes after OpenCV has run, a second process writing
the same index, a kill mid-write, a full disk, a strict umask, a wrong file in a cache.

Each test reproduces the fault for real (subprocesses, threads, resource limits, signals) and
checks that nothing hangs, nothing already written is lost, and the error is one line.
"""

from __future__ import annotations

import importlib.util
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_run import HANG_S

from placerec.index.store import PlaceIndex

PLACEREC = [sys.executable, "-c", "import sys; from placerec.cli.main import main; main(sys.argv[1:])"]


def run_command(cmd: list[str], cwd: Path, limit_bytes: int | None = None) -> subprocess.CompletedProcess[str]:
    """``cmd`` in a fresh process (a hang fails the test instead of stalling the suite), its files limited to
    ``limit_bytes`` if given: writes past it fail with EFBIG, as a full disk fails with ENOSPC."""
    def limit() -> None:
        if limit_bytes is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=HANG_S, env=env,
                              preexec_fn=limit)
    except subprocess.TimeoutExpired as e:
        out = e.stderr.decode() if isinstance(e.stderr, bytes) else e.stderr or ""
        pytest.fail(f"{cmd[-1][:200]} hung for {HANG_S} s; its last output: {out[-1000:]}")


def run(args: list[object], cwd: Path, limit_bytes: int | None = None) -> subprocess.CompletedProcess[str]:
    """``placerec ARGS`` in a fresh process (:func:`run_command`)."""
    return run_command([*PLACEREC, *map(str, args)], cwd, limit_bytes)


def run_steps(steps: list[list[object]], cwd: Path, limit_bytes: int | None = None
              ) -> list[subprocess.CompletedProcess[str]]:
    """Several CLI runs one after another in one fresh process (:func:`run_command`; one process start instead
    of one per run): a result per run, each with its own exit status and stderr."""
    mark = "placerec-test-exit"
    script = ("import json, sys\nfrom placerec.cli.main import main\n"
              "for args in json.loads(sys.argv[1]):\n"
              "    try:\n        main(args)\n        code = 0\n    except SystemExit as e:\n"
              "        code = e.code if isinstance(e.code, int) else 1\n"
              f"    print('{mark}', code, file=sys.stderr, flush=True)\n")
    p = run_command([sys.executable, "-c", script, json.dumps([[str(a) for a in step] for step in steps])], cwd,
                    limit_bytes)
    parts = p.stderr.split(f"{mark} ")
    out = []
    for i, step in enumerate(steps):
        assert i + 1 < len(parts), (p.returncode, p.stderr[-2000:])  # every run ended (the process did not die)
        code, _, _ = parts[i + 1].partition("\n")
        err = parts[i].split("\n", 1)[1] if i else parts[i]
        out.append(subprocess.CompletedProcess(list(map(str, step)), int(code), "", err))
    return out


def run_here(args: list[object], cwd: Path, capsys: pytest.CaptureFixture[str]) -> subprocess.CompletedProcess[str]:
    """The CLI in this process, for steps where no fault is injected (no process start: seconds saved)."""
    from placerec.cli.main import main

    capsys.readouterr()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    finally:
        os.chdir(old)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(list(map(str, args)), code, out.out, out.err)


def one_error_line(p: subprocess.CompletedProcess[str], *words: str, code: int = 1) -> str:
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == code, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and len(errors) == 1, p.stderr
    for w in words:
        assert w in errors[0], (w, errors[0])
    return errors[0]


def circle_images(folder: Path, n: int, size: int = 96, seed: int = 0) -> Path:
    """``n`` circular 'fisheye' frames with a manifest (path,x,y,cell) and no camera.json."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows = ["path,x,y,cell"]
    for i in range(n):
        img = np.zeros((size, size, 3), np.uint8)
        colour = tuple(int(c) for c in rng.integers(60, 255, 3))
        cv2.circle(img, (size // 2, size // 2), size // 2 - 4, colour, -1)
        a = 2 * np.pi * (i % 4) / 4
        tip = (int(size / 2 + 0.4 * size * np.cos(a)), int(size / 2 + 0.4 * size * np.sin(a)))
        cv2.line(img, (size // 2, size // 2), tip, (0, 0, 0), 4)
        cv2.imwrite(str(folder / f"im{i:02d}.jpg"), img)
        rows.append(f"im{i:02d}.jpg,{i % 4},{i // 4},{i % 4}")
    (folder / "m.csv").write_text("\n".join(rows) + "\n")
    return folder / "m.csv"


# ----------------------------------------------------------------------------- hangs


def test_every_stage_with_workers_after_geometry_detection(tmp_path):
    """No camera.json: the main process detects the geometry (OpenCV's thread pool runs), then forks
    two DataLoader workers. This used to hang forever in train and pretrain. The four stages run one
    after another in one fresh process (OpenCV's pool stays warm between them, as in a user's script)."""
    m = circle_images(tmp_path / "d", 16)
    common = ["--workers", "2", "--quiet"]
    stages = [
        ["index", "build", m, "--out", tmp_path / "idx", "--model", "resnet18", "--size", "64", "--batch", "4",
         "--no-cache"],
        ["evaluate", tmp_path / "idx", m, "--batch", "4", "--latency-samples", "2", "--no-cache"],
        ["train", m, "--task", "classify", "--out", tmp_path / "c.pt", "--epochs", "1", "--size", "32", "--batch", "4"],
        ["pretrain", tmp_path / "d", "--out", tmp_path / "p.pt", "--epochs", "1", "--size", "32", "--batch", "4"],
    ]
    runs = run_steps([[*a, *common] for a in stages], tmp_path)
    assert [(r.args[0], r.returncode) for r in runs] == [(a[0], 0) for a in stages], [r.stderr[-2000:] for r in runs]
    assert (tmp_path / "c.pt").is_file() and (tmp_path / "p.pt").is_file()


# ----------------------------------------------------------------------------- destructive --out


def test_build_never_replaces_a_folder_that_is_not_an_index(tmp_path, capsys):
    m = circle_images(tmp_path / "data", 6)
    before = sorted(p.name for p in (tmp_path / "data").iterdir())
    p = run_here(["index", "build", m, "--out", tmp_path / "data", "--model", "resnet18", "--size", "64",
                  "--workers", "0"], tmp_path, capsys)
    one_error_line(p, "--out", "holds the input", code=2)  # the folder of the manifest and its images
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == before
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "a.txt").write_text("mine")
    p = run_here(["index", "build", m, "--out", tmp_path / "other", "--model", "resnet18", "--size", "64",
                  "--workers", "0", "--overwrite"], tmp_path, capsys)
    one_error_line(p, "--out", "not a placerec index", code=2)  # with --overwrite too
    assert (tmp_path / "other" / "a.txt").read_text() == "mine"
    shutil.rmtree(tmp_path / "other")
    (tmp_path / "notes.txt").write_text("precious")
    p = run_here(["index", "build", m, "--out", tmp_path / "notes.txt", "--model", "resnet18", "--size", "64",
                  "--workers", "0"], tmp_path, capsys)
    one_error_line(p, "notes.txt", "is a file", code=2)
    assert (tmp_path / "notes.txt").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "notes.txt"]  # nothing hidden appeared
    # an empty folder is fine to write, an existing index to replace with --overwrite
    (tmp_path / "empty").mkdir()
    for again in ([], ["--overwrite"]):
        p = run_here(["index", "build", m, "--out", tmp_path / "empty", "--model", "resnet18", "--size", "64",
                      "--workers", "0", "--quiet", "--no-cache", *again], tmp_path, capsys)
        assert p.returncode == 0, p.stderr


# ----------------------------------------------------------------------------- concurrent writers


def test_concurrent_adds_lose_nothing(tmp_path, capsys):
    m = circle_images(tmp_path / "d", 18)
    rows = m.read_text().splitlines()
    (tmp_path / "d" / "base.csv").write_text("\n".join(rows[:1] + rows[1:7]) + "\n")
    (tmp_path / "d" / "a.csv").write_text("\n".join(rows[:1] + rows[7:13]) + "\n")
    (tmp_path / "d" / "b.csv").write_text("\n".join(rows[:1] + rows[13:19]) + "\n")
    p = run_here(["index", "build", tmp_path / "d" / "base.csv", "--out", tmp_path / "idx", "--model", "resnet18",
                  "--size", "64", "--workers", "0", "--quiet", "--no-cache"], tmp_path, capsys)
    assert p.returncode == 0, p.stderr
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    procs = [subprocess.Popen([*PLACEREC, "index", "add", str(tmp_path / "idx"), str(tmp_path / "d" / f"{n}.csv"),
                               "--workers", "0", "--quiet", "--no-cache"], cwd=tmp_path, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for n in ("a", "b")]
    outs = [pr.communicate(timeout=HANG_S) for pr in procs]
    assert [pr.returncode for pr in procs] == [0, 0], outs
    idx = PlaceIndex.load(tmp_path / "idx")
    names = sorted(Path(r["path"]).name for r in idx.references)
    assert names == [f"im{i:02d}.jpg" for i in range(18)]
    assert len(idx) == 18


def _versions(n_a: int = 30, n_b: int = 50) -> tuple[PlaceIndex, PlaceIndex]:
    rng = np.random.default_rng(0)
    out = []
    for n in (n_a, n_b):
        emb = rng.normal(size=(n, 8)).astype(np.float32)
        out.append(PlaceIndex.build(emb, [{"path": f"/r/{n}/{i}.jpg"} for i in range(n)], ["path"],
                                    meta={"model": {"digest": "d"}}))
    return out[0], out[1]


def test_readers_never_see_a_half_written_index(tmp_path):
    a, b = _versions()
    a.save(tmp_path / "ix")
    stop = threading.Event()
    seen: list[int] = []
    errors: list[BaseException] = []

    def reader() -> None:
        while not stop.is_set():
            try:
                idx = PlaceIndex.load(tmp_path / "ix")
                n = len(idx)
                assert n in (30, 50) and idx.meta["count"] == n
                assert all(r["path"].startswith(f"/r/{n}/") for r in idx.references)  # one version's rows
                seen.append(n)
            except BaseException as e:  # noqa: BLE001 - any failure of a read is the finding
                errors.append(e)
                return

    t = threading.Thread(target=reader)
    t.start()
    for i in range(40):
        (b if i % 2 == 0 else a).save(tmp_path / "ix")
    stop.set()
    t.join()
    assert not errors, errors[0]
    assert len(set(seen)) == 2 and len(seen) > 10
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ix.lock", "ix"]


# ----------------------------------------------------------------------------- kills mid-write


_KILLED_MID_SWITCH = """
import os, sys
import numpy as np
import placerec.core.io as pio
from placerec.index import PlaceIndex
pio._exchange = lambda a, b: False          # a file system without an atomic exchange
real, calls = os.replace, []
def replace(src, dst):
    calls.append(dst)
    if len(calls) == {kill_at}:
        os._exit(9)                         # killed: no clean-up runs
    real(src, dst)
pio.os.replace = replace
n = 50
PlaceIndex.build(np.ones((n, 8), np.float32), [{{"path": f"/r/{{n}}/{{i}}.jpg"}} for i in range(n)], ["path"],
                 meta={{"model": {{"digest": "d"}}}}).save(sys.argv[1])
"""


@pytest.mark.parametrize("kill_at, expect", [(1, 30), (2, 50)])
def test_kill_between_the_two_renames_is_recovered(tmp_path, kill_at, expect):
    """File systems without an atomic exchange take two renames. Killed after the first (old moved
    aside), there is no index at the path: the next open finishes the switch, since the new
    directory was complete. Killed before it, the old index stays. Either way leftovers go."""
    a, _ = _versions()
    a.save(tmp_path / "ix")
    p = subprocess.run([sys.executable, "-c", _KILLED_MID_SWITCH.format(kill_at=kill_at), str(tmp_path / "ix")],
                       capture_output=True, text=True, timeout=HANG_S)
    assert p.returncode == 9, p.stderr
    assert (tmp_path / "ix").exists() == (kill_at == 1)
    assert any(p.name.startswith(".ix.") and p.name != ".ix.lock" for p in tmp_path.iterdir())  # leftovers
    back = PlaceIndex.load(tmp_path / "ix")
    assert len(back) == expect
    assert sorted(p.name for p in (tmp_path / "ix").iterdir()) == ["index.faiss", "meta.json", "references.csv"]
    a.save(tmp_path / "ix")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ix.lock", "ix"]


def test_an_error_between_the_two_renames_restores_the_old_index(tmp_path, monkeypatch):
    import placerec.core.io as pio

    a, b = _versions()
    a.save(tmp_path / "ix")
    monkeypatch.setattr(pio, "_exchange", lambda x, y: False)
    real = os.replace
    calls = []

    def fails_second(src, dst):  # type: ignore[no-untyped-def]
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(5, "Input/output error", str(dst))
        return real(src, dst)

    monkeypatch.setattr(pio.os, "replace", fails_second)
    with pytest.raises(OSError):
        b.save(tmp_path / "ix")
    monkeypatch.setattr(pio.os, "replace", real)
    assert len(PlaceIndex.load(tmp_path / "ix")) == 30
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ix.lock", "ix"]


def test_sigkill_during_repeated_writes_leaves_a_loadable_index(tmp_path):
    a, _ = _versions()
    a.save(tmp_path / "ix")
    code = (
        "import numpy as np, sys\n"
        "from placerec.index import PlaceIndex\n"
        "rng = np.random.default_rng(1)\n"
        "for i in range(10**6):\n"
        "    n = int(rng.integers(20, 400))\n"
        "    PlaceIndex.build(rng.normal(size=(n, 64)).astype(np.float32), [{'path': f'/r/{n}/{j}'} for j in range(n)],"
        " ['path']).save(sys.argv[1])\n"
        "    print(i, flush=True)\n"
    )
    rng = np.random.default_rng(0)
    for _ in range(3):
        pr = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "ix")], stdout=subprocess.PIPE, text=True)
        assert pr.stdout is not None
        pr.stdout.readline()  # it is writing now
        time.sleep(float(rng.uniform(0.05, 0.4)))
        pr.send_signal(signal.SIGKILL)
        pr.wait()
        idx = PlaceIndex.load(tmp_path / "ix")
        assert len(idx) == idx.meta["count"] and all(r["path"].startswith(f"/r/{len(idx)}/") for r in idx.references)
    a.save(tmp_path / "ix")  # the next writer removes whatever a killed one left
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ix.lock", "ix"]


# ----------------------------------------------------------------------------- disk full


def test_disk_full_during_build_and_evaluate_keeps_what_was_there(tmp_path, capsys):
    m = circle_images(tmp_path / "d", 8)
    base = ["--model", "resnet18", "--size", "64", "--workers", "0", "--quiet", "--no-cache"]
    ev = ["evaluate", tmp_path / "idx", m, "--out", tmp_path / "rep", "--workers", "0", "--latency-samples", "0",
          "--no-cache", "--quiet"]
    assert run_here(["index", "build", m, "--out", tmp_path / "idx", *base], tmp_path, capsys).returncode == 0
    assert run_here(ev, tmp_path, capsys).returncode == 0
    before = {f.name: f.read_bytes() for f in (tmp_path / "idx").iterdir()}
    report = {f.name: f.read_bytes() for f in (tmp_path / "rep").iterdir()}
    assert "report.json" in report
    # the disk fills (no file may pass 4 kB) during a rebuild, a report's replacement and a Rerun recording (its
    # writer only logs a failed write and leaves the file cut short, issue #42 §2): one process runs the three
    rec = ["evaluate", tmp_path / "idx", m, "--rerun", tmp_path / "rec.rrd", "--workers", "0", "--latency-samples",
           "0", "--no-cache", "--quiet"]
    steps = [["index", "build", m, "--out", tmp_path / "idx", *base, "--size", "96", "--overwrite"],
             [*ev, "--overwrite"]]
    if importlib.util.find_spec("rerun") is not None:
        steps.append(rec)
    runs = run_steps(steps, tmp_path, limit_bytes=4096)
    one_error_line(runs[0], str(tmp_path / "idx" / "local.npy"))  # the first file of the index to grow past 4 kB
    one_error_line(runs[1], str(tmp_path / "rep"))  # names the report
    assert {f.name: f.read_bytes() for f in (tmp_path / "idx").iterdir()} == before
    assert {f.name: f.read_bytes() for f in (tmp_path / "rep").iterdir()} == report
    assert sorted(p.name for p in tmp_path.iterdir()) == [".idx.lock", "d", "idx", "rep"]  # no temporary, no .rrd
    pytest.importorskip("rerun")
    one_error_line(runs[2], str(tmp_path / "rec.rrd"))
    assert run_here(rec, tmp_path, capsys).returncode == 0 and (tmp_path / "rec.rrd").stat().st_size > 4096


# ----------------------------------------------------------------------------- permissions


@pytest.mark.parametrize("umask, dir_mode, file_mode", [(0o022, 0o755, 0o644), (0o077, 0o700, 0o600)])
def test_index_files_follow_the_umask(tmp_path, umask, dir_mode, file_mode):
    a, _ = _versions()
    old = os.umask(umask)
    try:
        a.save(tmp_path / "ix")
    finally:
        os.umask(old)
    assert (tmp_path / "ix").stat().st_mode & 0o777 == dir_mode
    assert {f.stat().st_mode & 0o777 for f in (tmp_path / "ix").iterdir()} == {file_mode}


# ----------------------------------------------------------------------------- caches


def test_a_wrong_onnx_file_in_the_cache_is_never_used(tmp_path):
    pytest.importorskip("onnxruntime")
    import torch

    from placerec.inference import onnx_backend
    from placerec.models.embedder import load_model

    a = load_model("resnet18", weights="random", input_size=64, seed=1)
    b = load_model("resnet18", weights="random", input_size=64, seed=2)
    assert a.digest != b.digest
    onnx_backend.ort_session(a, tmp_path)
    folder = tmp_path / "onnx"
    shutil.copy(folder / f"{a.digest[:24]}_64.onnx", folder / f"{b.digest[:24]}_64.onnx")  # b's name, a's weights
    onnx_backend._sessions.clear()
    sess = onnx_backend.ort_session(b, tmp_path)
    x = torch.from_numpy(np.random.default_rng(3).normal(size=(2, 3, 64, 64)).astype(np.float32))
    with torch.inference_mode():
        ref = b.embedder.eval()(x).numpy()
    assert np.abs(onnx_backend.run_ort(sess, x) - ref).max() < 1e-4


def test_queries_do_not_grow_the_embedding_cache(tmp_path, monkeypatch, capsys):
    """Query embeddings are never cached; the one file a first query may write is backends.json (its
    batch-1 backend choice). The in-process choices are emptied first: an earlier test's choice for
    the same network made this test pass or fail by suite order."""
    from placerec.cli.main import main
    from placerec.inference import backends

    monkeypatch.setattr(backends, "_CHOICES", {})
    m = circle_images(tmp_path / "d", 6)
    cache = tmp_path / "cache"
    monkeypatch.setenv("PLACEREC_CACHE", str(cache))
    with pytest.raises(SystemExit):
        main(["index", "build", str(m), "--out", str(tmp_path / "idx"), "--model", "resnet18", "--size", "64",
              "--workers", "0", "--quiet"])
    files = sorted(p.relative_to(cache) for p in cache.rglob("*") if p.is_file())
    stamp = {f: (cache / f).stat().st_mtime_ns for f in files if f.name != "backends.json"}
    assert len(stamp) >= 2  # the embedding store's files, which queries must leave alone
    for _ in range(2):
        with pytest.raises(SystemExit) as e:
            main(["query", str(tmp_path / "idx"), str(tmp_path / "d" / "im03.jpg"), "--json"])
        assert e.value.code == 0
    assert sorted(p.relative_to(cache) for p in cache.rglob("*") if p.is_file()) == files
    assert {f: (cache / f).stat().st_mtime_ns for f in stamp} == stamp
    out = capsys.readouterr().out
    assert json.loads(out.strip().splitlines()[-1])["neighbors"][0]["path"].endswith("im03.jpg")


class _FailsInWorker:
    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> int:
        from placerec.core.errors import PlacerecError

        raise PlacerecError(f"/data/img{i}.jpg: not a readable image (corrupt or truncated?); replace or remove it")


def test_an_error_inside_a_worker_becomes_its_own_one_line_message():
    from placerec.core.errors import PlacerecError, one_line
    from placerec.core.workers import make_loader

    with pytest.raises(PlacerecError) as e:
        list(make_loader(_FailsInWorker(), 2, workers=1))  # type: ignore[arg-type]
    assert "Traceback" in str(e.value)  # what torch re-raises in the main process
    assert one_line(str(e.value)) == ("/data/img0.jpg: not a readable image (corrupt or truncated?); replace or "
                                      "remove it")


def test_disk_full_during_training_keeps_the_last_checkpoint(tmp_path, capsys):
    m = circle_images(tmp_path / "d", 8)
    args = ["train", m, "--task", "classify", "--out", tmp_path / "c.pt", "--epochs", "1", "--size", "32", "--workers",
            "0", "--batch", "4", "--quiet"]
    assert run_here(args, tmp_path, capsys).returncode == 0
    before = {f.name: f.read_bytes() for f in tmp_path.glob("c.*")}
    one_error_line(run([*args, "--seed", "1", "--overwrite"], tmp_path, limit_bytes=64 * 1024), "c.")
    assert {f.name: f.read_bytes() for f in tmp_path.glob("c.*")} == before  # config.json included
    assert not list(tmp_path.glob(".c.*"))
