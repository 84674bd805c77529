"""Shared fixtures: a tiny rendered warehouse and an isolated embedding cache."""

from __future__ import annotations

import os
from pathlib import Path

if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest -n 2: one core per worker, also for the processes a test starts
    os.environ.update(OMP_NUM_THREADS="1", PLACEREC_THREADS="1")

import pytest
import torch

from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset

DATA = Path(__file__).parent / "data"

torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PLACEREC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


# The slowest modules first (their summed test times, pytest -n 2 on the 2-core EPYC: 98, 78, 67, 56, 55, 52, 47, 45,
# 41 s): with --dist loadfile each worker takes whole modules in collection order, so a long module collected last
# would keep one worker busy long after the other ran out of work.
SLOW_FIRST = ["test_ray.py", "test_faults.py", "test_odometry.py", "test_train.py", "test_write_safety.py",
              "test_bad_input.py", "test_pretext.py", "test_adapt.py", "test_sensors.py"]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


TINY = SceneConfig(rows=8, cols=3, size=64, seed=3)


@pytest.fixture(scope="session")
def tiny_wh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 sweeps (2 train, 1 test) of an 8 x 3 cell aisle at 64 px, plus 12 unlabelled images."""
    out = tmp_path_factory.mktemp("wh")
    return render_dataset(out, TINY, sweeps=3, unlabelled=12)


@pytest.fixture(scope="session")
def train_wh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 sweeps (3 train, 1 test) of a 12 x 2 cell aisle at 64 px: 6 places of 2 ft for training tests."""
    out = tmp_path_factory.mktemp("train_wh")
    return render_dataset(out, SceneConfig(rows=12, cols=2, size=64, seed=5), sweeps=4, unlabelled=0)


@pytest.fixture(scope="session")
def small_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with ``wh`` (2 sweeps of a 10-row aisle at 64 px, one 40-frame drive with odometry and a
    kidnap) and ``idx`` (an off-the-shelf Lite0 index of its training sweep): what a tracked run needs."""
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    root = tmp_path_factory.mktemp("drive")
    render_dataset(root / "wh", SceneConfig(rows=10, size=64, kidnaps=1, seed=3), sweeps=2, unlabelled=0,
                   sequences=1, sequence_frames=40)
    build_index(root / "wh" / "manifest.csv", root / "idx", model="efficientnet_lite0", input_size=64,
                split="train", options=EmbedOptions(workers=0))
    return root
