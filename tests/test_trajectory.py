"""Trajectories in evo's terms: TUM files evo reads as placerec meant them, APE and RPE that are evo's
numbers, and the --tum writers under the write rule."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.errors import OptionError
from placerec.evaluation.trajectory import (
    Trajectory,
    check_tum_out,
    pooled,
    read_tum,
    tum_files,
    write_tum,
)


def _loop(n: int = 120) -> Trajectory:
    """A robot driving a 6 x 4 m loop at 0.1 m per frame, heading along the way (placerec's convention)."""
    s = np.linspace(0, 2 * math.pi, n, endpoint=False)
    xy = np.stack([3 * np.cos(s), 2 * np.sin(s)], 1)
    d = np.gradient(xy, axis=0)
    heading = (np.degrees(np.arctan2(-d[:, 0], d[:, 1]))) % 360  # forward = (-sin h, cos h)
    return Trajectory("loop", np.arange(n) * 0.1, xy, heading)


def test_tum_files_read_by_evo_hold_the_positions_and_the_heading_as_yaw(tmp_path):
    """A yaw without the +90 degrees (placerec's heading 0 faces +y, a TUM body's x axis is forward) or
    quaternions in evo's wxyz order written as xyzw would fail here."""
    from evo.tools import file_interface

    tr = _loop()
    write_tum(tmp_path / "a.tum", tr)
    assert (tmp_path / "a.tum").read_text().startswith("# placerec trajectory")
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "a.tum"))  # evo's own reader
    assert np.allclose(traj.positions_xyz[:, :2], tr.xy) and np.allclose(traj.timestamps, tr.t)
    q = traj.orientations_quat_wxyz
    yaw = np.degrees(np.arctan2(2 * q[:, 0] * q[:, 3], 1 - 2 * q[:, 3] ** 2))
    fwd = np.stack([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))], 1)  # the body's x axis in the map
    along = np.gradient(tr.xy, axis=0)
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    assert (fwd * along).sum(1).min() > 0.99  # x forward, along the drive
    back = read_tum(tmp_path / "a.tum")
    assert np.allclose(((back.heading - tr.heading + 180) % 360) - 180, 0, atol=1e-6)


def test_ape_and_rpe_are_evos_numbers_and_a_shift_is_the_ape():
    """A hand-written APE (e.g. one that aligned the trajectories first) or an RPE over frames instead
    of metres would disagree with evo's own entry points or give a shifted copy a non-zero RPE."""
    import evo.main_ape
    import evo.main_rpe
    from evo.core.metrics import PoseRelation, Unit

    from placerec.evaluation.trajectory import to_evo

    ref = _loop()
    rng = np.random.default_rng(0)
    noisy = Trajectory("est", ref.t, ref.xy + rng.normal(0, 0.05, ref.xy.shape),
                       ref.heading + rng.normal(0, 2, len(ref)))
    got = pooled([(ref, noisy)], delta_m=1.0)
    ape = evo.main_ape.ape(to_evo(ref), to_evo(noisy), PoseRelation.translation_part, align=False).stats
    rpe = evo.main_rpe.rpe(to_evo(ref), to_evo(noisy), PoseRelation.translation_part, delta=1.0,
                           delta_unit=Unit.meters, all_pairs=True, pairs_from_reference=True).stats
    assert got["ape_m"]["rmse"] == pytest.approx(ape["rmse"]) and got["ape_m"]["max"] == pytest.approx(ape["max"])
    assert got["rpe_m"]["mean"] == pytest.approx(rpe["mean"]) and got["rpe_m"]["pairs"] > 50
    shifted = Trajectory("est", ref.t, ref.xy + [0.3, 0.4], ref.heading)
    got = pooled([(ref, shifted)])
    assert got["ape_m"]["mean"] == pytest.approx(0.5) and got["ape_m"]["max"] == pytest.approx(0.5)
    assert got["rpe_m"]["max"] == pytest.approx(0.0, abs=1e-9) and got["rpe_deg"]["max"] == pytest.approx(0, abs=1e-6)
    # segments pool their errors: two halves score as the whole for APE
    half = len(ref) // 2
    parts = pooled([(ref.subset(np.arange(half)), shifted.subset(np.arange(half))),
                    (ref.subset(np.arange(half, len(ref))), shifted.subset(np.arange(half, len(ref))))])
    assert parts["segments"] == 2 and parts["ape_m"]["pairs"] == len(ref)
    short = pooled([(ref.subset(np.arange(3)), shifted.subset(np.arange(3)))], delta_m=100.0)
    assert short["rpe_m"]["mean"] is None  # no pair 100 m apart: no RPE, no error


def test_tum_outputs_follow_the_write_rule(tmp_path):
    """--tum must never replace a file placerec did not write (a user's TUM ground truth), and a run
    of several sequences writes one file per sequence."""
    files = tum_files(tmp_path / "run.tum", ["seq 1", "b"], truth=True)
    assert files[("seq 1", "estimate")].name == "run.seq_1.tum" and files[("b", "truth")].name == "run.b.truth.tum"
    one = tum_files(tmp_path / "run.tum", ["a"], truth=True)
    assert one[("a", "estimate")].name == "run.tum" and one[("a", "truth")].name == "run.truth.tum"
    theirs = tmp_path / "run.truth.tum"
    theirs.write_text("0 0 0 0 0 0 0 1\n")
    with pytest.raises(OptionError, match="not a placerec TUM trajectory"):
        check_tum_out(tmp_path / "run.tum", ["a"], truth=True, overwrite=True)
    theirs.unlink()
    write_tum(tmp_path / "run.tum", _loop())
    with pytest.raises(OptionError, match="--overwrite"):
        check_tum_out(tmp_path / "run.tum", ["a"], truth=False)
    assert check_tum_out(tmp_path / "run.tum", ["a"], truth=False, overwrite=True)
    with pytest.raises(OptionError, match="input"):
        check_tum_out(tmp_path / "run.tum", ["a"], truth=False, inputs=[tmp_path / "run.tum"], overwrite=True)


@pytest.fixture(scope="module")
def drive(small_drive):
    return small_drive


def test_track_tum_and_evaluate_track_report_evo_on_the_same_fixes(drive, tmp_path):
    """The TUM file must hold exactly the fixes track prints (lost frames left out) and the truth; the
    track report's APE covers the frames not lost, in two segments cut at the kidnap."""
    frames = drive / "wh" / "sequences" / "manifest.csv"
    out = tmp_path / "fixes.tum"
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--json", "--particles", "300",
                                 "--tum", str(out)])
    assert r.exit_code == 0, r.output
    fixes = [json.loads(s) for s in r.stdout.strip().splitlines()]
    given = [f["answer"] for f in fixes if not f["answer"]["lost"]]
    est, truth = read_tum(out), read_tum(tmp_path / "fixes.truth.tum")
    assert len(truth) == 40 and len(est) == len(given) > 0
    assert np.allclose(est.xy, [[a["x"], a["y"]] for a in given], atol=1e-6)
    rows = list(csv.DictReader(frames.open()))
    assert np.allclose(truth.xy, [[float(w["x"]), float(w["y"])] for w in rows])
    again = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--tum", str(out)])
    assert again.exit_code == 2 and "--overwrite" in again.output and "Traceback" not in again.output

    rep_dir = tmp_path / "rep"
    r = CliRunner().invoke(app, ["evaluate", str(drive / "idx"), str(frames), "--track", "--particles", "300",
                                 "--out", str(rep_dir), "--quiet"])
    assert r.exit_code == 0 and "evo APE" in r.output, r.output
    rep = json.loads((rep_dir / "report.json").read_text())
    tr = rep["trajectory"]
    assert tr["tool"] == "evo" and tr["segments"] == 2  # the kidnap cuts the drive in two
    got = list(csv.DictReader((rep_dir / "frames.csv").open()))
    keep = [g for g in got if g["lost"] == "0"]
    e = np.array([float(g["error_m"]) for g in keep])
    assert tr["ape_m"]["pairs"] == len(keep) and tr["ape_m"]["max"] == pytest.approx(e.max(), abs=2e-3)


def test_score_trajectory_pairs_poses_by_time_and_refuses_in_one_line():
    """From a new user's pass: an estimate that leaves lost frames out was refused with a raw ValueError
    (rows paired one by one), a 100 s offset was scored as if it matched, and bad shapes failed deep
    inside numpy."""
    import placerec
    from placerec.core.errors import PlacerecError

    ref = _loop()
    keep = np.r_[0:40, 45:len(ref)]  # five frames lost
    est = Trajectory("est", ref.t[keep], ref.xy[keep] + [0.3, 0.4], ref.heading[keep])
    m = placerec.score_trajectory(ref, est)
    assert m["matched"] == len(keep) and m["ape_m"]["mean"] == pytest.approx(0.5)
    late = Trajectory("late", ref.t + 100.0, ref.xy, ref.heading)
    with pytest.raises(PlacerecError, match="no poses within"):
        placerec.score_trajectory(ref, late)
    with pytest.raises(PlacerecError, match="more than 0 metres"):
        placerec.score_trajectory(ref, est, delta_m=-1)
    with pytest.raises(PlacerecError, match=r"shape \(10, 2\), needs \(60, 2\)"):
        Trajectory("x", np.arange(60.0), np.zeros((10, 2)))


def test_the_api_names_do_not_clash_with_the_subpackages(tmp_path):
    """placerec.odometry (the function) was replaced by the subpackage placerec.odometry once that was
    imported: a second call raised 'module object is not callable'. No API name may be a subpackage's."""
    import pkgutil

    import placerec

    subpackages = {m.name for m in pkgutil.iter_modules(placerec.__path__)}
    assert not subpackages & set(placerec.__all__)
    import placerec.odometry.lidar  # noqa: F401  (what the first call loads)

    assert callable(placerec.lidar_odometry) and callable(placerec.track)
