"""maghand estimate at scale: many recordings on worker processes or a Dask cluster, long ones in chunks; the
poses those of one sequential pass (maghand.live.chunked)."""

import numpy as np
import pytest

from maghand.cli.estimate import main
from maghand.io import recording
from maghand.live import chunked
from maghand.sim.simulator import Simulator
from tests.conftest import COMMITTED

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

GENERAL = str(COMMITTED / "general")
#: no start-up choice of side and size (short recordings); one runtime (``auto`` picks the fastest by timing)
KNOWN = ["--model", GENERAL, "--hand", "right", "--hand-scale", "1.0", "--runtime", "litert"]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scale")
    for k, seed in enumerate((31, 32)):
        recording.save(Simulator().session("free", 80, seed=seed), folder / f"s{k}.h5")
    singles = {}
    for name in ("s0.h5", "s1.h5"):  # the reference: one in-process sequential pass each
        out = folder / f"single-{name}"
        assert main(["--recording", str(folder / name), "--out", str(out), "--workers", "1", *KNOWN]) == 0
        singles[name] = recording.load(out)
    return folder, singles


def assert_same(out, single):
    np.testing.assert_array_equal(out.extras["estimate"], single.extras["estimate"])
    np.testing.assert_array_equal(out.extras["residual"], single.extras["residual"])
    np.testing.assert_array_equal(out.valid, single.valid)


def test_plan_chunks_cover_every_frame_once_with_warmup_and_seam():
    assert chunked.plan_chunks(100, 100, 30) == [chunked.Chunk(0, 0, 100, 100)]
    chunks = chunked.plan_chunks(250, 100, 30, seam=5)
    assert chunks == [
        chunked.Chunk(0, 0, 100, 105),
        chunked.Chunk(70, 100, 200, 205),
        chunked.Chunk(170, 200, 250, 250),
    ]


def test_a_folder_on_two_worker_processes_gives_the_single_passes(sessions, tmp_path):
    folder, singles = sessions
    (tmp_path / "in").mkdir()
    for name in singles:
        (tmp_path / "in" / name).write_bytes((folder / name).read_bytes())
    assert (
        main(["--recording", str(tmp_path / "in"), "--out-dir", str(tmp_path / "out"), "--workers", "2", *KNOWN]) == 0
    )
    for name, single in singles.items():
        assert_same(recording.load(tmp_path / "out" / name), single)


def test_chunks_whose_warmup_reaches_the_start_are_the_single_pass(sessions, tmp_path):
    folder, singles = sessions
    out = tmp_path / "o.h5"
    args = ["--recording", str(folder / "s0.h5"), "--out", str(out), "--workers", "1", *KNOWN]
    assert main([*args, "--chunk-frames", "30", "--warmup-frames", "60"]) == 0
    result = recording.load(out)
    assert_same(result, singles["s0.h5"])  # order and assembly: every chunk after its warm-up from frame 0
    assert result.attrs["chunks"] == 3 and result.attrs["chunk_seam_position_m"] == 0.0
    lagged = {}
    for name, chunks in (("one", []), ("chunks", ["--chunk-frames", "30", "--warmup-frames", "60"])):
        path = tmp_path / f"lag-{name}.h5"
        assert main([*args[:2], "--out", str(path), *args[4:], "--lag", "2", *chunks]) == 0
        lagged[name] = recording.load(path).extras["estimate"]
    np.testing.assert_array_equal(lagged["chunks"], lagged["one"])  # the fixed lag over the assembled records
    assert not np.array_equal(lagged["one"], singles["s0.h5"].extras["estimate"])


def test_the_seams_tell_the_difference_from_the_single_pass(tmp_path):
    """A chunk after the first starts from its warm-up, not the sequential pass's state: its poses may differ
    (the finger angles' memory is long: two tracks in different basins fit equally well), and the seam attributes
    are the largest difference on the seam's frames, where the first chunk, run on, is the sequential pass."""
    source = tmp_path / "long.h5"
    recording.save(Simulator().session("free", 160, seed=31), source)
    runs = {}
    for name, options in (("single", []), ("warm", ["--warmup-frames", "40"]), ("cold", ["--warmup-frames", "0"])):
        chunks = ["--chunk-frames", "80"] if options else []
        out = tmp_path / f"{name}.h5"
        assert main(["--recording", str(source), "--out", str(out), "--workers", "1", *chunks, *options, *KNOWN]) == 0
        runs[name] = recording.load(out)
    single = runs["single"].extras["estimate"]
    seam = slice(80, 80 + chunked.SEAM_FRAMES)
    for name in ("warm", "cold"):
        estimate, attrs = runs[name].extras["estimate"], runs[name].attrs
        np.testing.assert_array_equal(estimate[:80], single[:80])  # the first chunk is the sequential pass
        differs = np.abs(estimate[seam] - single[seam])
        assert attrs["chunks"] == 2
        assert attrs["chunk_seam_position_m"] == differs[:, :3].max()
        assert attrs["chunk_seam_angle_deg"] == differs[:, 7:].max()
    assert runs["cold"].attrs["chunk_seam_position_m"] > 1e-4  # a cold start is millimetres away at first


def test_the_dask_scheduler_gives_the_single_passes(sessions, tmp_path):
    distributed = pytest.importorskip("distributed")
    folder, singles = sessions
    files = [str(folder / name) for name in singles]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as c:
        assert (
            main(["--recording", *files, "--out-dir", str(tmp_path), "--scheduler", c.scheduler_address, *KNOWN]) == 0
        )
    for name, single in singles.items():
        assert_same(recording.load(tmp_path / name), single)


def test_refusals_name_the_problem(sessions, tmp_path, capsys, monkeypatch):
    folder, _ = sessions
    files = [str(folder / "s0.h5"), str(folder / "s1.h5")]
    with pytest.raises(SystemExit) as exit_:
        main(["--recording", *files, "--out", str(tmp_path / "o.h5"), *KNOWN])
    assert exit_.value.code == 2 and "--out-dir" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["--recording", str(tmp_path), "--out-dir", str(tmp_path / "o"), *KNOWN])
    assert exit_.value.code == 2 and "no .h5 recording" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["--recording", files[0], "--out-dir", str(tmp_path), "--workers", "0", *KNOWN])
    assert exit_.value.code == 2 and "--workers" in capsys.readouterr().err
    assert main(["--recording", *files, "--out-dir", str(folder), *KNOWN]) == 2  # the outputs would be the inputs
    assert "input" in capsys.readouterr().err
    (tmp_path / "s1.h5").write_text("keep me")
    assert main(["--recording", *files, "--out-dir", str(tmp_path), *KNOWN]) == 2
    assert "--overwrite" in capsys.readouterr().err and not (tmp_path / "s0.h5").exists()  # checked before work
    monkeypatch.setitem(__import__("sys").modules, "distributed", None)
    assert main(["--recording", files[0], "--out-dir", str(tmp_path / "d"), "--dask", *KNOWN]) == 2
    assert "dask[distributed]" in capsys.readouterr().err


@pytest.mark.slow
def test_the_start_ups_side_and_size_carried_to_a_later_chunk_give_the_single_pass(tmp_path):
    """``--as-live``, side and size unknown: chosen over the first frames, carried with the frame counter's phase to
    the second chunk, which after 600 frames of warm-up gives the sequential pass's poses within 1e-9 m and 1e-6
    degrees (the refined fit's work carried over frames, ``frame_calls``, is spread by what each frame's own fit
    leaves, so a restart's fit is not the two passes' bit for bit until their tracks are). In hindsight (the
    default): the next test."""
    source = tmp_path / "long.h5"
    recording.save(Simulator().session("free", 1300, seed=11), source)
    spec = chunked.EstimatorSpec((COMMITTED / "general").resolve(), runtime="litert")
    carried = chunked.decide_hand(spec, source, 1300)
    assert carried is not None and carried.side == "right" and carried.hand_scale != 1.0
    common = ["--model", GENERAL, "--runtime", "litert", "--workers", "1", "--as-live"]
    assert main(["--recording", str(source), "--out", str(tmp_path / "single.h5"), *common]) == 0
    chunks = ["--chunk-frames", "650", "--warmup-frames", "600"]
    assert main(["--recording", str(source), "--out", str(tmp_path / "chunks.h5"), *chunks, *common]) == 0
    single, chunked_ = recording.load(tmp_path / "single.h5"), recording.load(tmp_path / "chunks.h5")
    assert chunked_.attrs["chunks"] == 2 and chunked_.attrs["chunk_seam_position_m"] <= 1e-9
    assert chunked_.attrs["chunk_seam_angle_deg"] <= 1e-6
    np.testing.assert_allclose(chunked_.extras["estimate"], single.extras["estimate"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(chunked_.extras["residual"], single.extras["residual"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(chunked_.valid, single.valid)


@pytest.mark.slow
def test_in_hindsight_the_hand_is_known_from_the_first_frame_the_api_agrees_and_chunks_are_one_pass(tmp_path):
    """A left hand 4 % small, its side and size not given, 200 frames. By default (in hindsight) they are chosen
    over the first frames first and every frame is estimated as that hand, forward and backward, the first 72 too,
    which the adapter estimates while it still chooses (SIDE_FRAMES + 2 x SCALE_FRAMES); ``--as-live`` gives the
    adapter's poses. Measured here: palm median 0.75 -> 0.53 mm over the session, 1.26 -> 0.59 over the first 72
    frames (over 18 sessions of 300 frames: docs/live-output.md). ``maghand.estimate`` gives the command's poses for
    either; the output's attributes say which. In two chunks (60 frames of warm-up each way) the poses are the one
    pass's within 1e-5 m and 0.1 degrees (measured 1.8e-6 m, 0.018 degrees on the second chunk's frames)."""
    from maghand.forward.hand import HandModel
    from maghand.live.api import estimate
    from maghand.sim.variation import scaled_hand

    hand = scaled_hand("left", 0.96, HandModel("left").fingertip_mounting)
    source = tmp_path / "small.h5"
    recording.save(Simulator(hand=hand).session("paper", 200, seed=605), source)
    truth = recording.load(source).pose_true
    common = ["--recording", str(source), "--model", GENERAL, "--runtime", "litert", "--workers", "1"]
    palm, poses = {}, {}
    for hindsight, options in ((True, []), (False, ["--as-live"])):
        out = tmp_path / f"{hindsight}.h5"
        assert main([*common, "--out", str(out), *options]) == 0
        rec = recording.load(out)
        assert rec.attrs["hindsight"] == hindsight and rec.attrs["hand"] == "left"
        poses[hindsight] = rec.extras["estimate"]
        palm[hindsight] = np.linalg.norm(poses[hindsight][:, :3] - truth[:, :3], axis=1)
        api = estimate(source, GENERAL, runtime="litert", hindsight=hindsight)
        np.testing.assert_allclose(api.pose, poses[hindsight], rtol=0, atol=1e-9)
    assert np.median(palm[True]) < 0.85 * np.median(palm[False])
    assert np.median(palm[True][:72]) < 0.7 * np.median(palm[False][:72])
    chunks = tmp_path / "chunks.h5"
    assert main([*common, "--out", str(chunks), "--chunk-frames", "100", "--warmup-frames", "60"]) == 0
    rec = recording.load(chunks)
    assert rec.attrs["chunks"] == 2 and rec.attrs["chunk_seam_position_m"] <= 1e-5
    difference = np.abs(rec.extras["estimate"] - poses[True])
    assert difference[:, :3].max() <= 1e-5 and difference[:, 7:].max() <= 0.1
