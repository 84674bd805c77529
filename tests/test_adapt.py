"""placerec adapt: pairs from the drives' order and odometry only, batches whose group labels are
true to those pairs, and an embedding that learns them on a held-out drive."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from placerec.core.errors import PlacerecError
from placerec.data.manifest import read_manifest
from placerec.models.embedder import load_model, read_checkpoint
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.adapt import AdaptSpec, adapt
from placerec.training.tasks.adapt import (
    Drive,
    PairRules,
    drives_of,
    group_batches,
    metric_loss,
    mine_revisits,
    propagate_revisits,
    sequence_scores,
)
from placerec.training.trainer import OptimConfig


@pytest.fixture(scope="module")
def drives_wh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 24 x 2 cell aisle (7.3 m) at 64 px, 2 sweeps, and 3 unlabelled drives of 80 frames."""
    out = tmp_path_factory.mktemp("adapt_wh")
    return render_dataset(out, SceneConfig(rows=24, cols=2, size=64, seed=2), sweeps=2, unlabelled=0,
                          adapt_drives=3, sequence_frames=80)


def _two_drives(drives_wh: Path, tmp_path: Path) -> Path:
    """Two of the fixture's three drives (paths made absolute): for the tests of resuming and refusing, where
    what the model learns is not asserted."""
    rows = list(csv.DictReader((drives_wh / "drives" / "manifest.csv").open()))
    two = sorted({r["sequence"] for r in rows})[:2]
    kept = [r for r in rows if r["sequence"] in two]
    out = tmp_path / "two.csv"
    with out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "path": str(drives_wh / "drives" / r["path"])} for r in kept)
    return out


def test_the_drives_manifest_holds_no_positions(drives_wh: Path) -> None:
    cols = (drives_wh / "drives" / "manifest.csv").read_text().splitlines()[0].split(",")
    assert cols == ["path", "sequence", "timestamp", "x_odom", "y_odom", "heading_odom"]


def test_pairs_follow_the_rules_brute_force(drives_wh: Path) -> None:
    m = read_manifest(drives_wh / "drives" / "manifest.csv")
    drives = drives_of(m)
    assert len(drives) == 3 and all(len(d.rows) == 80 for d in drives)
    rules = PairRules(pos_m=0.3, neg_m=1.0, max_gap_s=3.0, max_turn_deg=45.0)
    d = drives[0]
    xo = np.array([float(m.rows[i]["x_odom"]) for i in d.rows])
    yo = np.array([float(m.rows[i]["y_odom"]) for i in d.rows])
    ho = np.array([float(m.rows[i]["heading_odom"]) for i in d.rows])
    pos, neg = d.relations(rules)
    for i in range(0, 80, 7):
        for j in range(80):
            dist = np.hypot(xo[i] - xo[j], yo[i] - yo[j])  # integrated odometry keeps the recorded distances
            turn = abs((ho[i] - ho[j] + 180) % 360 - 180)
            want_pos = i != j and dist <= 0.3 + 1e-6 and abs(d.t[i] - d.t[j]) <= 3.0 and turn <= 45.0 + 1e-6
            assert pos[i, j] == want_pos or abs(dist - 0.3) < 1e-3, (i, j, dist)
            assert neg[i, j] == (dist >= 1.0) or abs(dist - 1.0) < 1e-3, (i, j, dist)


def test_without_odometry_pairs_come_from_time() -> None:
    d = Drive(np.arange(50), np.arange(50) * 0.1, None)
    pos, neg = d.relations(PairRules(pos_s=0.25, neg_s=2.0))
    i, j = np.nonzero(pos)
    assert (np.abs(i - j) <= 2).all() and pos[10, 12] and not pos[10, 13] and not pos[10, 10]
    assert neg[0, 20] and not neg[0, 19]


def test_every_batch_is_true_to_the_pairs(drives_wh: Path) -> None:
    m = read_manifest(drives_wh / "drives" / "manifest.csv")
    drives = drives_of(m)
    rules = PairRules()
    rel = {int(d.rows[0]): (d, *d.relations(rules)) for d in drives}
    batches = group_batches(drives, rules, groups=4, per_group=3, n_batches=20, rng=np.random.default_rng(1))
    assert batches == group_batches(drives, rules, 4, 3, 20, np.random.default_rng(1))  # seeded
    for b in batches:
        d, pos, neg = next(v for v in rel.values() if b[0] in set(v[0].rows.tolist()))
        local = {int(r): k for k, r in enumerate(d.rows)}
        assert all(r in local for r in b), "a batch mixes drives without revisits"
        idx = np.array([local[r] for r in b])
        g = np.arange(len(b)) // 3
        for a in range(len(b)):
            for c in range(len(b)):
                if g[a] != g[c]:
                    assert neg[idx[a], idx[c]], "two groups hold the same place"
                elif idx[a] != idx[c] and (a % 3 == 0 or c % 3 == 0):
                    assert pos[idx[a], idx[c]], "a member is not a positive of its anchor"


def test_sequence_scores_match_brute_force() -> None:
    rng = np.random.default_rng(3)
    d = rng.random((30, 25))
    got = sequence_scores(d, 3)
    for i in range(30):
        for j in range(25):
            vals = [d[i + k, j + k] for k in range(-3, 4) if 0 <= i + k < 30 and 0 <= j + k < 25]
            assert got[i, j] == pytest.approx(np.mean(vals), rel=1e-5)


def test_revisits_are_found_where_two_drives_pass_the_same_places() -> None:
    """Two drives along one line of 200 places (drive B starts 40 places later and sees them
    with noise; a third drive elsewhere): matches pair the same places, none reach the third."""
    rng = np.random.default_rng(0)
    places = rng.normal(size=(260, 16))

    def frames(start: int, n: int, noise: float) -> np.ndarray:
        e = places[start:start + n] + rng.normal(scale=noise, size=(n, 16))
        return e / np.linalg.norm(e, axis=1, keepdims=True)

    emb = np.concatenate([frames(0, 120, 0.3), frames(40, 120, 0.5), rng.normal(size=(120, 16))])
    emb[240:] /= np.linalg.norm(emb[240:], axis=1, keepdims=True)
    drives = [Drive(np.arange(k * 120, (k + 1) * 120), np.arange(120) * 0.1, None) for k in range(3)]
    found = mine_revisits(emb, drives, window=5, ratio=0.8)
    pairs = [(a, b) for a, bs in found.items() for b in bs if a < 120]
    assert len(pairs) > 50  # most of the 80 shared places
    assert all(b - 120 == a - 40 for a, b in pairs)  # every one the same place
    assert not any(b >= 240 or a >= 240 for a, bs in found.items() for b in bs)


def test_batches_take_half_their_positives_from_revisits(drives_wh: Path) -> None:
    m = read_manifest(drives_wh / "drives" / "manifest.csv")
    drives = drives_of(m)
    # pretend every frame of drive 0 was matched to the same-index frame of drive 1
    revisits = {int(a): [int(b)] for a, b in zip(drives[0].rows, drives[1].rows)}
    revisits.update({int(b): [int(a)] for a, b in zip(drives[0].rows, drives[1].rows)})
    batches = group_batches(drives, PairRules(), 4, 4, 30, np.random.default_rng(2), revisits)
    seen = 0
    for b in batches:
        for g in range(4):
            group = b[4 * g:4 * g + 4]
            anchor, members = group[0], group[1:]
            other = [r for r in members if r not in set(next(d for d in drives if anchor in d.rows).rows.tolist())]
            assert other == [r for r in members if r in revisits.get(anchor, [])]
            assert len(other) == (1 if anchor in revisits else 0)  # one match to give, per_group 4 asks for 2
            seen += len(other)
    assert seen > 0


def test_a_revisit_spreads_along_both_drives_by_odometry() -> None:
    """Drive A moves 0.1 m a frame, drive B 0.05 m a frame along the same line: one match (A 10, B 40)
    pairs A's frames within 0.5 m of frame 10 with B's frames as far along B's path."""
    a = Drive(np.arange(0, 30), np.arange(30) * 0.1, np.c_[np.zeros(30), np.arange(30) * 0.1])
    b = Drive(np.arange(30, 110), np.arange(80) * 0.1, np.c_[np.zeros(80), np.arange(80) * 0.05])
    c = Drive(np.arange(110, 130), np.arange(20) * 0.1, None)  # no odometry: keeps its matches only
    found = propagate_revisits({10: [70], 70: [10], 115: [20], 20: [115]}, [a, b, c], reach_m=0.5, tol_m=0.01)
    for i in range(5, 16):  # A frame i is 0.1 (i - 10) m from frame 10; B frame 40 + 2 (i - 10) as far from 40
        assert 30 + 40 + 2 * (i - 10) in found[i], i
    assert all(len(v) == 1 for k, v in found.items() if k < 30 and k != 20)
    assert 4 not in found and 16 not in found
    assert found[115] == [20]


def test_too_short_drives_are_refused_in_one_line() -> None:
    d = Drive(np.arange(20), np.arange(20) * 0.1, np.c_[np.zeros(20), np.arange(20) * 0.02])  # 0.4 m in all
    with pytest.raises(PlacerecError, match="no drive has 4 frames that are pairwise different places"):
        group_batches([d], PairRules(), 4, 2, 1, np.random.default_rng(0))


def test_adaptation_learns_the_pairs_of_a_held_out_drive(drives_wh: Path, tmp_path: Path) -> None:
    """Scored on a drive the run never saw: neither trained on nor used to pick its checkpoint (issue #42 §3.9:
    the validation drive, which chose the best epoch, was the one scored)."""
    from placerec.data.manifest import write_manifest

    frames = drives_wh / "drives" / "manifest.csv"
    m = read_manifest(frames)
    last = m.rows[-1]["sequence"]
    seen = tmp_path / "seen.csv"  # the first two drives: the run trains on one and validates on the other
    write_manifest(seen, [{**r, "path": str(f)} for r, f in zip(m.rows, m.files) if r["sequence"] != last], m.columns)
    spec = AdaptSpec(size=64, groups=4, per_group=4, fine_tune=True, whiten=0)
    out = adapt(seen, tmp_path / "ad.pt", spec, OptimConfig(epochs=3, lr=3e-4, batch=16, optimizer="adam"),
                workers=0)
    ck = read_checkpoint(out)
    assert ck["task"] == "embed" and ck["head"]["adapted"] and ck["meta"]["pairs"] == "odometry"
    held_out = drives_of(m)[-1:]  # the third drive: never seen by the run
    assert all(m.rows[i]["sequence"] == last for i in held_out[0].rows)
    batches = group_batches(held_out, PairRules(), 4, 4, 12, np.random.default_rng(7))
    loss = metric_loss("ms")
    from placerec.data.camera import resolve_geometry
    from placerec.data.omni import load_and_preprocess

    geo = resolve_geometry(m)

    def held_out_loss(model: str) -> float:
        emb = load_model(model, input_size=64) if model == "efficientnet_lite0" else load_model(model)
        cfg = emb.config
        vals = []
        with torch.no_grad():
            for b in batches:
                x = torch.from_numpy(np.stack([load_and_preprocess(m.files[i], geo, 64, cfg.mean, cfg.std) for i in b]))
                vals.append(float(loss(emb.embedder(x), torch.arange(len(b)) // 4)))
        return float(np.mean(vals))

    before, after = held_out_loss("efficientnet_lite0"), held_out_loss(str(out))
    assert after < 0.8 * before, (before, after)


def test_adapt_cli_refuses_other_settings_on_resume_and_names_the_file(drives_wh: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from placerec.cli.main import main

    args = ["adapt", str(_two_drives(drives_wh, tmp_path)), "--out", str(tmp_path / "a.pt"), "--epochs", "1",
            "--groups", "4", "--per-group", "2", "--workers", "0", "--quiet"]
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code in (0, None)
    assert (tmp_path / "a.last.pt").is_file() and (tmp_path / "a.log.csv").is_file()
    with pytest.raises(SystemExit) as e:
        main([*args[:-1], "--resume", "--epochs", "2", "--loss", "triplet", "--quiet"])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "--resume" in err and "a.last.pt" in err and "Traceback" not in err
    # the yaw augmentation and each pair rule by its option's name (a new user's pass: --max-yaw changed on a
    # resume went unnoticed, and a rule's change read "--rules {...} (now {...})")
    for extra, changed in ((["--max-yaw", "90"], "--max-yaw 10.0 (now 90.0)"), (["--pos-m", "0.5"],
                                                                                "--pos-m 0.3 (now 0.5)")):
        with pytest.raises(SystemExit) as e:
            main([*args[:-1], "--resume", "--epochs", "2", *extra, "--quiet"])
        err = capsys.readouterr().err
        assert e.value.code == 1 and changed in err and "rules" not in err, err
    bad = tmp_path / "bad.csv"
    with bad.open("w", newline="") as fh:  # one drive of 6 frames: no batch can be made
        w = csv.writer(fh)
        w.writerow(["path", "sequence"])
        for r in list(csv.reader((drives_wh / "drives" / "manifest.csv").open()))[1:7]:
            w.writerow([str(drives_wh / "drives" / r[0]), "one"])
    for extra, words in (([], "too few to fit a whitening"), (["--epochs", "1"], "no drive has 8 frames")):
        with pytest.raises(SystemExit) as e:
            main(["adapt", str(bad), "--out", str(tmp_path / "b.pt"), "--workers", "0", "--quiet", *extra])
        err = capsys.readouterr().err
        assert e.value.code == 1 and words in err and "Traceback" not in err
        assert not (tmp_path / "b.pt").exists()


def test_whitening_decorrelates_and_the_embedder_applies_it_as_fitted() -> None:
    import hashlib
    import json
    from dataclasses import asdict, replace

    import torch.nn.functional as F

    from placerec.models.embedder import Embedder, build_embedder, state_digest
    from placerec.training.tasks.adapt import fit_whitening

    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 12)) @ rng.normal(size=(12, 12))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    mu, p = fit_whitening(x, 6, shrink=0.0)
    z = (x - mu) @ p
    assert np.allclose(np.cov(z.T, bias=True), np.eye(6), atol=1e-8)  # white, without shrinkage
    mu2, p2 = fit_whitening(x, 6, shrink=0.05)
    cov = np.cov(((x - mu2) @ p2).T, bias=True)
    assert np.allclose(cov, np.diag(np.diag(cov)), atol=1e-8) and (np.diag(cov) < 1).all()

    emb = build_embedder("resnet18", "random", input_size=32)
    old = {k: v for k, v in asdict(emb.config).items()
           if k not in ("init", "prenorm", "photometric", "stage", "regions")}  # fields added since, at their defaults
    h = hashlib.sha256(json.dumps(old, sort_keys=True).encode())
    for k in sorted(emb.state_dict()):
        t = emb.state_dict()[k].detach().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    assert state_digest(emb.config, emb.state_dict()) == h.hexdigest()  # earlier indexes still verify
    emb.eval()
    imgs = torch.randn(5, 3, 32, 32)
    with torch.no_grad():
        pooled = F.normalize(emb.pooled(imgs), dim=1).double().numpy()
        mu, p = fit_whitening(rng.normal(size=(600, 512)), 16)
        white = Embedder(replace(emb.config, proj_dim=16, prenorm=True), emb.backbone).eval()
        white.proj.weight.copy_(torch.from_numpy(p.T.astype(np.float32)))
        white.proj.bias.copy_(torch.from_numpy((-mu @ p).astype(np.float32)))
        got = white(imgs).double().numpy()
    want = (pooled - mu) @ p
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    assert np.allclose(got, want, atol=1e-4)


def test_adapt_by_whitening_alone_writes_an_embedder_an_index_accepts(drives_wh: Path, tmp_path: Path) -> None:
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions
    from placerec.models.registry import backbone_spec

    out = adapt(drives_wh / "drives" / "manifest.csv", tmp_path / "w.pt", AdaptSpec(whiten=32),
                workers=0)
    ck = read_checkpoint(out)
    assert ck["embedder"]["prenorm"] and ck["embedder"]["proj_dim"] == 32
    # the descriptor an index of the name takes (issue #41), not the last stage pooled globally (21 points worse)
    assert (ck["embedder"]["stage"], ck["embedder"]["regions"]) == backbone_spec("efficientnet_lite0").descriptor
    assert ck["meta"]["whitening"]["frames"] == 240 and not ck["meta"]["whitening"]["fine_tuned"]
    assert not (tmp_path / "w.last.pt").exists()  # nothing trained, nothing to resume
    assert ck["meta"]["whitening"]["method"] == "pairs" and ck["meta"]["whitening"]["within_drives"] > 0
    assert ck["meta"]["whitening"]["across_drives"] > 0  # 3 drives of one aisle: revisits are found
    idx = build_index(drives_wh / "manifest.csv", tmp_path / "idx", model=str(out),
                      options=EmbedOptions(cache_dir=None, workers=0))
    assert idx.dim == 32
    from placerec.inference.build import index_summary

    info = index_summary(idx, tmp_path / "idx")
    assert info["pooling"] == "gem" and info["projection"] == "whitening (placerec adapt), 32 dimensions"


def test_fine_tuning_then_whitening_resumes_and_keeps_what_was_learnt(drives_wh: Path, tmp_path: Path,
                                                                      caplog: pytest.LogCaptureFixture) -> None:
    """The whitening is fitted on the fine-tuned backbone's pooled descriptor (not on a learnt
    projection, nor on the whitening an earlier run wrote into the same file), with GeM's learnt p."""
    frames = _two_drives(drives_wh, tmp_path)
    spec = AdaptSpec(size=64, groups=4, per_group=2, fine_tune=True, whiten=32, proj_dim=16)
    optim = OptimConfig(epochs=1, lr=1e-3, batch=8, optimizer="adam")
    out = adapt(frames, tmp_path / "ft.pt", spec, optim, workers=0)
    last = read_checkpoint(out.with_suffix(".last.pt"))
    ck = read_checkpoint(out)
    assert ck["embedder"]["proj_dim"] == 32 and ck["embedder"]["prenorm"] and ck["meta"]["whitening"]["fine_tuned"]
    tuned_p = float(last["embedder_state"]["pool.p"])
    assert tuned_p != 3.0  # learnt (it starts at 3): else the next check proves nothing
    assert float(load_model(str(out)).embedder.pool.p.detach()) == pytest.approx(tuned_p)
    with caplog.at_level("INFO"):
        out2 = adapt(frames, tmp_path / "ft.pt", spec, replace(optim, epochs=2, lr=5e-4), workers=0, resume=True)
    ck2 = read_checkpoint(out2)
    assert ck2["embedder"]["proj_dim"] == 32 and ck2["meta"]["whitening"]["fine_tuned"]
    assert read_checkpoint(out2.with_suffix(".last.pt"))["train_state"]["epoch"] == 1  # 0-based: the second epoch
    log_rows = out2.with_suffix(".log.csv").read_text().splitlines()
    assert len(log_rows) == 3 and float(log_rows[2].split(",")[1]) == pytest.approx(5e-4)  # the new --lr, said
    assert "continuing with --lr 0.0005 (the run's last epochs used 0.001)" in caplog.text
    caplog.clear()
    with caplog.at_level("INFO"):
        adapt(frames, tmp_path / "ft.pt", spec, replace(optim, epochs=1, lr=5e-4), workers=0, resume=True)
    assert "trained 2 epoch(s) already and --epochs is 1: nothing to train" in caplog.text
    with pytest.raises(PlacerecError, match=r"other settings: --whiten 32 \(now 16\)"):
        adapt(frames, tmp_path / "ft.pt", replace(spec, whiten=16), replace(optim, epochs=3), workers=0, resume=True)


def test_pair_whitening_shrinks_what_varies_within_a_place_brute_force() -> None:
    """Frames of one place differ in 4 loud nuisance dimensions and share 4 quiet place dimensions:
    PCA whitening keeps the nuisance as loud as the places, the pair-learnt whitening removes it.
    Brute force: the whitened pair differences have identity covariance, components come strongest
    first."""
    from placerec.training.tasks.adapt import fit_pair_whitening, fit_whitening

    rng = np.random.default_rng(0)
    places = rng.normal(0, 1, (100, 4))
    x = np.concatenate([np.repeat(places, 2, 0) + rng.normal(0, 0.05, (200, 4)), rng.normal(0, 5, (200, 4))], 1)
    pairs = np.arange(200).reshape(100, 2)

    def partner_found(z: np.ndarray) -> float:
        d = ((z[:, None] - z[None]) ** 2).sum(2)
        np.fill_diagonal(d, np.inf)
        return float(np.mean(d.argmin(1) == (np.arange(200) ^ 1)))

    mu, p = fit_pair_whitening(x, pairs, 8, reg=0.0)
    df = x[pairs[:, 0]] - x[pairs[:, 1]]
    assert np.allclose(p.T @ (df.T @ df / len(df)) @ p, np.eye(8), atol=1e-8)
    var = ((x - mu) @ p).var(0)
    assert np.all(np.diff(var) <= 1e-9)
    assert partner_found((x - mu) @ p) == 1.0
    mu4, p4 = fit_pair_whitening(x, pairs, 4, reg=0.0)
    assert partner_found((x - mu4) @ p4) == 1.0 and p4.shape == (8, 4)
    mu_pca, p_pca = fit_whitening(x, 8, 0.0)
    assert partner_found((x - mu_pca) @ p_pca) < 0.3
    with pytest.raises(ValueError, match="no pairs"):
        fit_pair_whitening(x, np.zeros((0, 2)), 4)


def test_positive_pairs_are_the_drives_positives_and_the_revisits_once() -> None:
    from placerec.training.tasks.adapt import positive_pairs

    a = Drive(np.arange(5), np.arange(5) * 0.1, np.c_[np.arange(5) * 0.2, np.zeros(5)])  # 0.2 m steps
    b = Drive(np.arange(5, 8), np.arange(3) * 0.1, np.c_[np.arange(3) * 2.0, np.zeros(3)])  # 2 m steps: none
    got = positive_pairs([a, b], PairRules(pos_m=0.3), {1: [6], 6: [1]})
    assert sorted(map(tuple, got.tolist())) == [(0, 1), (1, 2), (1, 6), (2, 3), (3, 4)]


def test_one_drive_in_time_order_is_whitened_by_pca_and_one_with_odometry_by_pairs(drives_wh: Path,
                                                                                   tmp_path: Path) -> None:
    """One traversal with only its frame order (a user's single recorded route) has no pairs of one place
    seen apart, only neighbours in time; pair whitening on them was measured to cost sequence matching
    along the route 7-31 points, so adapt falls back to PCA there and keeps pairs where odometry (or a
    second drive) gives real ones. Fails if the rule is lost or applied to drives with odometry."""
    import csv

    rows = [r for r in csv.DictReader((drives_wh / "drives" / "manifest.csv").open())]
    first = [r for r in rows if r["sequence"] == rows[0]["sequence"]]
    for r in first:
        r["path"] = str(drives_wh / "drives" / r["path"])
    for name, cols in (("time", ["path", "sequence", "timestamp"]), ("odo", list(rows[0].keys()))):
        from placerec.data.manifest import write_manifest

        write_manifest(tmp_path / f"{name}.csv", [{k: r[k] for k in cols} for r in first], cols)
    white = {name: read_checkpoint(adapt(tmp_path / f"{name}.csv", tmp_path / f"{name}.pt", AdaptSpec(whiten=16),
                                         workers=0))["meta"]["whitening"]["method"] for name in ("time", "odo")}
    assert white == {"time": "pca", "odo": "pairs"}
