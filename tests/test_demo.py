from placerec.apps.demo import DemoConfig, _complete, summary_markdown
from placerec.models.embedder import build_embedder, save_checkpoint
from placerec.training.presets import PRESETS


def test_a_demo_stage_is_redone_when_its_settings_changed(tmp_path):
    ck = tmp_path / "pretext.pt"
    assert not _complete(ck, 1)
    emb = build_embedder("resnet18", "random", pooling="avg", input_size=32)
    save_checkpoint(ck, emb, task="pretext", meta={"task": {"labels": "relative"}, "history": [{}, {}]})
    assert _complete(ck, 2, {"task": {"labels": "relative"}})
    assert not _complete(ck, 3, {"task": {"labels": "relative"}})  # fewer epochs than asked
    assert not _complete(ck, 2, {"task": {"labels": "absolute"}})  # an older demo's pretext
    ck.write_bytes(b"truncated")
    assert not _complete(ck, 0)
    # issue #42 review: a fine-tuning of the same settings on a re-rendered data set (other rows) was kept
    save_checkpoint(ck, emb, task="classify", meta={"spec": {"size": 64}, "data": "/d/manifest.csv",
                                                     "train_rows": 90, "val_rows": 10, "history": [{}]})
    assert _complete(ck, 1, {"spec": {"size": 64}, "data": "/d/manifest.csv"}, rows=100)
    assert not _complete(ck, 1, {"spec": {"size": 64}, "data": "/d/manifest.csv"}, rows=120)
    assert not _complete(ck, 1, {"spec": {"size": 64}, "data": "/other/manifest.csv"}, rows=100)


def test_demo_sizes_come_from_the_presets_table():
    assert DemoConfig() == DemoConfig.from_preset("demo")
    full = DemoConfig.full()
    assert (full.input_size, full.train_epochs, full.step) == (PRESETS["full"].input_size, 100, 20)
    # the published settings' pretext is the thesis's best, 4 patches, turned within a quarter slot (issue
    # #43); the CPU budgets keep 3 patches within 30 degrees (bug: --full ran the CPU budget's pretext)
    assert (full.patches, full.pretrain_max_rotation) == (4, 22.5)
    assert (DemoConfig().patches, DemoConfig().pretrain_max_rotation) == (3, 30.0) == (PRESETS["cpu"].patches, 30.0)
    text = summary_markdown({"config": DemoConfig().__dict__, "timings_s": {"train": 1.0, "train_imagenet": 2.0},
                             "results": []})
    assert "absolute labels" in text and "from its stem and from ImageNet" in text and "from ImageNet: 2 s" in text
    assert "robot poses the references never had" in text
    assert "Tracking" not in text  # no tracking row without a tracking result
    trk = {"method": "m", "report": "track_report", "frames": 10, "kidnaps": [{"frames_to_recover": 3}],
           "tracker": {"accuracy": 0.5, "within_fix_radius": 0.9, "error_m": {"p50": 0.1, "p95": 0.3}},
           "single_image": {"accuracy": 0.4, "error_m": {"p50": 0.2, "p95": 2.0}}}
    text = summary_markdown({"config": DemoConfig().__dict__, "timings_s": {"track": 12.0}, "results": [],
                             "tracking": trk})
    assert "| tracker | 50.0% | 90.0% | 0.10 / 0.30 m | 3 |" in text and "tracking 12 s" in text


def test_the_summary_gives_a_classifier_accuracy_only_to_rows_that_trained_one():
    from placerec.apps.demo import summary_table

    base = {"recall@1": 0.875, "recall@5": 0.9, "recall@10": 0.95, "accuracy": 0.868, "median_m": 0.04,
            "p95_m": 0.3, "within_1m": 0.97, "latency_p50_ms": 5.0, "recall@1_0.5m": 0.70, "recall@1_1m": 0.75,
            "recall@1_2m": 0.8, "recall@5_1m": 0.9}
    table = summary_table([{"method": "ss", **base, "classifier_accuracy": 0.626},
                           {"method": "off the shelf", **base, "classifier_accuracy": None}])
    lines = table.splitlines()
    assert "classifier cell accuracy" in lines[0].split("|")[2] and "recall@1 <= 1 m" in lines[0].split("|")[4]
    assert lines[2].startswith("| ss | 62.6% | 70.0% | 75.0% | 80.0% | 90.0% | 86.8% |")
    assert lines[3].startswith("| off the shelf | - | 70.0% |")
    assert all(ln.count("|") == lines[0].count("|") for ln in lines)


def test_the_summary_says_how_far_the_best_row_beats_the_untrained_control():
    """The gap is the best non-control row's recall@1 within 1 m minus the control's, and a gap under
    15 points is called out. Fails if the control is compared with itself, or the worst row is taken."""
    from placerec.apps.demo import control_gap

    rows = [{"method": "a", "recall@1_1m": 0.60}, {"method": "b", "recall@1_1m": 0.76},
            {"method": "untrained ResNet18 (random weights, control)", "recall@1_1m": 0.50}]
    gap = control_gap(rows)
    assert gap is not None and gap["best"] == "b" and abs(gap["gap_points"] - 26.0) < 1e-9
    cfg = DemoConfig().__dict__
    text = summary_markdown({"config": cfg, "timings_s": {}, "results": [{**r, **_ROW} for r in rows]})
    assert "76.0% vs 50.0%, +26.0 points." in text
    rows[1]["recall@1_1m"] = 0.55
    text = summary_markdown({"config": cfg, "timings_s": {}, "results": [{**r, **_ROW} for r in rows]})
    assert "under 15 points" in text
    assert control_gap(rows[:2]) is None  # no control row: nothing to compare


_ROW = {"accuracy": 0.5, "median_m": 0.2, "p95_m": 2.0, "latency_p50_ms": 5.0, "queries": 10, "report": "r",
        "build_s": 1.0, "evaluate_s": 1.0}


def test_a_demo_folder_with_its_index_locks_is_its_own():
    """A demo stopped after its index stage resumes (bug: the writers' lock beside each of its indexes,
    .index_N.lock, was taken for a file of the user's, and the resume refused); a user's file still counts."""
    import tempfile
    from pathlib import Path

    from placerec.apps.demo import DEMO

    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        for name in ("demo.json", ".index_0.lock", "index_0", "notes.txt"):
            (out / name).write_text("")
        assert DEMO.foreign_entries(out) == ["notes.txt"]
