"""maghand score (the paper's metrics of a recording's estimate) and maghand plot (a session over time)."""

import json
from pathlib import Path

import numpy as np
import pytest

from maghand.cli import build_parser as maghand_parser
from maghand.cli.estimate import main as estimate_main
from maghand.cli.plot import main as plot_main
from maghand.cli.score import main as score_main
from maghand.io import recording
from maghand.metrics import per_frame_errors, summary_report
from maghand.sim.simulator import Simulator

# score estimates a recording without an estimate with the default run: the derived copy (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("committed_cwd")

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory, derived_runs: Path) -> tuple[Path, Path]:
    """A simulated session (truth: pose_true and a noisier recorded pose) and maghand estimate's output of it (the
    default run, as the tests serve it)."""
    folder = tmp_path_factory.mktemp("score")
    session, poses = folder / "session.h5", folder / "poses.h5"
    recording.save(Simulator().session("free", 40, seed=11), session)
    model = str(derived_runs / "general")
    assert estimate_main(["--recording", str(session), "--out", str(poses), "--quiet", "--model", model]) == 0
    return session, poses


def scored(capsys, *argv) -> tuple[int, dict | str, str]:
    code = score_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, json.loads(out) if code == 0 and "--json" in argv else out, err


def test_the_score_is_the_papers_metrics_of_the_estimate_against_the_exact_truth(files, capsys):
    session, poses = files
    code, report, _ = scored(capsys, poses, "--json")
    assert code == 0 and report["truth"] == "exact" and report["estimate"] == "extras/estimate"
    rec = recording.load(poses)
    frames = np.flatnonzero(rec.valid)
    expected = summary_report(per_frame_errors(rec.extras["estimate"][frames], rec.pose_true[frames]), frames >= 5)
    for name in ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg"):
        assert report[name]["median"] == pytest.approx(expected[name]["median"])
        assert report[name]["p90"] == pytest.approx(expected[name]["p90"])
    assert set(report["finger_angle_deg_per_finger"]) == {"thumb", "index", "middle", "ring", "little"}
    assert report["frames"] == {"total": 40, "with_truth": 40, "estimate_valid": int(rec.valid.sum()), "scored": 40}


def test_the_table_names_every_measure_finger_and_the_papers_medians(files, capsys):
    code, text, _ = scored(capsys, files[1])
    assert code == 0
    for words in ("palm position (mm)", "quat. dist.", "palm rotation (°)", "finger angles (°)", "| little |"):
        assert words in text
    assert "| 0.4 |" in text and "| 2.07 |" in text  # the paper's medians beside ours
    assert "median errors over 40 frames" in text


def test_the_recorded_truth_is_the_estimate_inputs_pose(files, capsys):
    session, poses = files
    exact = scored(capsys, poses, "--json")[1]
    recorded = scored(capsys, poses, "--json", "--truth", "recorded")[1]
    rec = recording.load(poses)
    expected = np.median(per_frame_errors(rec.extras["estimate"], rec.extras["input_pose"])["palm_position_m"])
    assert recorded["truth"] == "recorded" and recorded["palm_position_m"]["median"] == pytest.approx(expected)
    assert recorded["palm_position_m"]["median"] != exact["palm_position_m"]["median"]


def test_a_recording_without_an_estimate_is_estimated_as_maghand_estimate_does(files, capsys):
    session, poses = files
    code, made, _ = scored(capsys, session, "--json")
    assert code == 0 and made["estimate"].startswith("estimated now")
    held = scored(capsys, poses, "--json")[1]
    assert made["palm_position_m"]["median"] == pytest.approx(held["palm_position_m"]["median"])
    code, _, err = scored(capsys, session, "--estimate-from", "recording")
    assert code == 2 and "no extras/estimate" in err and "--estimate-from estimator" in err
    code, ignored, err = scored(capsys, poses, "--json", "--estimator", "net")  # the file's own estimate, said so
    assert ignored == held and "--estimate-from estimator" in err
    net = scored(capsys, poses, "--json", "--estimate-from", "estimator", "--estimator", "net")[1]
    assert net["estimate"] == "estimated now (net)"
    assert net["palm_position_m"]["median"] != held["palm_position_m"]["median"]


def test_invalid_estimates_are_left_out_unless_asked(files, tmp_path, capsys):
    rec = recording.load(files[1])
    rec.valid[:10] = False
    partly = tmp_path / "partly.h5"
    recording.save(rec, partly)
    assert scored(capsys, partly, "--json")[1]["frames"]["scored"] == 30
    assert scored(capsys, partly, "--json", "--include-invalid")[1]["frames"]["scored"] == 40


def test_no_truth_no_score(files, tmp_path, capsys):
    rec = recording.load(files[0])
    live = recording.Recording(
        rec.time,
        rec.voltages,
        np.full_like(rec.pose, np.nan),
        np.zeros(40, bool),
        None,
        rec.attrs,
        {"estimate": rec.pose},
    )
    path = tmp_path / "live.h5"
    recording.save(live, path)
    code, _, err = scored(capsys, path)
    assert code == 2 and "no frame has a valid ground-truth pose" in err and "Traceback" not in err
    code, _, err = scored(capsys, path, "--truth", "exact")
    assert code == 2 and "no pose_true" in err
    code, _, err = scored(capsys, tmp_path / "missing.h5")
    assert code == 2 and "missing.h5" in err


def test_the_cdf_figure_is_written_and_never_over_a_file_without_overwrite(files, tmp_path, capsys, monkeypatch):
    figure = tmp_path / "cdf.png"
    assert scored(capsys, files[1], "--plot", figure)[0] == 0
    assert figure.read_bytes().startswith(PNG)
    figure.write_bytes(b"keep")
    code, _, err = scored(capsys, files[1], "--plot", figure)
    assert code == 2 and "--overwrite" in err and figure.read_bytes() == b"keep"
    drawn = []
    monkeypatch.setattr("maghand.plots.save_figure", lambda fig, path: drawn.append(fig) or path.write_bytes(b"drawn"))
    assert scored(capsys, files[1], "--plot", figure, "--overwrite")[0] == 0
    assert figure.read_bytes() == b"drawn" and len(drawn[0].axes) == 4  # three measures and the fingers
    for wrong in (tmp_path / "cdf.txt", files[1]):  # not a figure; the recording itself
        with pytest.raises(SystemExit) as stop:
            score_main([str(files[1]), "--plot", str(wrong), "--overwrite"])
        assert stop.value.code == 2 and wrong.name in capsys.readouterr().err


@pytest.fixture
def drawn(monkeypatch):
    """The figures maghand.plots draws: their panels' y labels kept, the file written as b"drawn" (rendering a PNG
    takes seconds; the tests that check real PNGs do without this)."""
    import matplotlib.pyplot as plt

    import maghand.plots as plots

    figures = []

    def keep(fig, path):
        figures.append([ax.get_ylabel() for ax in fig.axes])
        plt.close(fig)
        path.write_bytes(b"drawn")
        return path

    monkeypatch.setattr(plots, "save_figure", keep)
    return figures


def test_the_session_plot_shows_what_the_recording_holds(files, tmp_path, drawn, capsys):
    session, poses = files
    assert plot_main([str(poses), "--out", str(tmp_path / "est.png")]) == 0
    assert (tmp_path / "est.png").read_bytes() == b"drawn"
    assert drawn[-1] == [
        "palm position (mm)",
        "finger angle (°)",
        "valid",
        "residual (reduced χ²)",
        "palm position std (mm)",
    ]
    assert plot_main([str(session), "--out", str(tmp_path / "truth.png")]) == 0  # the recorded pose: no extras
    assert len(drawn[-1]) == 3
    rec = recording.load(poses)
    rec.extras["latency_ms"] = np.full(40, 2.5)
    recording.save(rec, tmp_path / "timed.h5")
    assert plot_main([str(tmp_path / "timed.h5"), "--out", str(tmp_path / "timed.png")]) == 0
    assert drawn[-1][-1] == "latency (ms)"
    assert "40 frames" in capsys.readouterr().out


def test_the_session_plot_refuses_what_it_cannot_draw(files, tmp_path, capsys, drawn):
    session, poses = files
    out = tmp_path / "s.png"
    out.write_bytes(b"keep")
    assert plot_main([str(poses), "--out", str(out)]) == 2 and out.read_bytes() == b"keep"
    assert "--overwrite" in capsys.readouterr().err
    assert plot_main([str(poses), "--out", str(out), "--overwrite"]) == 0 and out.read_bytes() == b"drawn"
    assert plot_main([str(session), "--out", str(tmp_path / "e.png"), "--source", "estimate"]) == 2
    assert "no extras/estimate" in capsys.readouterr().err
    for bad in (["--angles", "index_wiggle"], ["--out", str(tmp_path / "s.txt")]):
        with pytest.raises(SystemExit) as stop:
            plot_main([str(poses), "--out", str(tmp_path / "x.png"), *bad])
        assert stop.value.code == 2
    assert "index_wiggle" in capsys.readouterr().err
    assert plot_main([str(poses), "--out", str(tmp_path / "a.png"), "--angles", "ring_distal_flexion"]) == 0


@pytest.mark.parametrize("main, words", [(score_main, "--estimate-from"), (plot_main, "--angles")])
def test_help_shows_defaults_and_an_example(main, words, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    text = capsys.readouterr().out
    assert stop.value.code == 0 and words in text and "(default: auto)" in text and "examples:" in text
    assert "maghand score" in text or "maghand plot" in text


def test_maghand_lists_score_and_plot():
    text = maghand_parser().format_help()
    assert "score" in text and "plot" in text and "maghand score poses.h5" in text


def test_the_session_plot_is_a_png_written_into_place(files, tmp_path):
    out = tmp_path / "session.png"
    assert plot_main([str(files[1]), "--out", str(out)]) == 0
    assert out.read_bytes().startswith(PNG) and [p.name for p in tmp_path.iterdir()] == ["session.png"]


EDGES = {  # which of the 40 frames have a valid estimate
    "first frames invalid": np.arange(40) >= 10,
    "last frames invalid": np.arange(40) < 30,
    "a gap": (np.arange(40) < 15) | (np.arange(40) >= 25),
    "a single valid frame": np.arange(40) == 20,
    "a single valid frame before a full window": np.arange(40) == 2,
}


@pytest.mark.parametrize("edge", EDGES)
def test_session_edges_are_scored_over_exactly_the_valid_frames_and_plotted(
    files, tmp_path, capsys, drawn, monkeypatch, edge
):
    """Score: the frames scored are the valid ones, the medians theirs (numpy over those frames), the
    full-history part only the frames with 5 before them (empty where none has); plot: every frame drawn with
    its validity (the invalid ones shaded) and the valid count in the title."""
    from maghand import plots

    real, seen = plots.plot_session, []
    monkeypatch.setattr(plots, "plot_session", lambda *a, **k: seen.append(a) or real(*a, **k))
    rec = recording.load(files[1])
    valid = EDGES[edge]
    rec.valid[:] = valid
    path = tmp_path / "edge.h5"
    recording.save(rec, path)
    code, report, _ = scored(capsys, path, "--json")
    assert code == 0 and report["frames"]["scored"] == int(valid.sum())
    frames = np.flatnonzero(valid)
    errors = per_frame_errors(rec.extras["estimate"][frames], rec.pose_true[frames])
    assert report["palm_position_m"]["median"] == pytest.approx(np.median(errors["palm_position_m"]))
    full = frames >= 5
    if full.any():
        expected = np.median(errors["finger_angle_deg"][full])
        assert report["full_history"]["finger_angle_deg"]["median"] == pytest.approx(expected)
    else:
        assert report["full_history"] == {}
    assert plot_main([str(path), "--out", str(tmp_path / "edge.png")]) == 0
    time_s, pose, shown, _, title = seen[-1]
    assert len(time_s) == 40 and shown.tolist() == valid.tolist() and title.endswith(f"{int(valid.sum())} valid")


def test_both_hands_live_estimate_is_scored_on_its_first_hand(files, tmp_path, capsys):
    """A both-hands ``maghand live --record`` estimate (N, 64: right then left): the score is the first hand's
    32 values against the truth; the second hand's values (here NaN in its first frames) do not count."""
    rec = recording.load(files[1])
    first = np.array(rec.extras["estimate"], dtype=float)
    second = first + 0.05
    second[:10] = np.nan
    live = recording.Recording(
        rec.time,
        rec.voltages,
        np.full_like(rec.pose, np.nan),
        np.zeros(40, bool),
        rec.pose_true,
        rec.attrs,
        {"estimate": np.hstack([first, second])},
    )
    path = tmp_path / "both.h5"
    recording.save(live, path)
    code, report, _ = scored(capsys, path, "--json")
    assert code == 0 and report["frames"]["scored"] == 40
    expected = np.median(per_frame_errors(first, rec.pose_true)["palm_position_m"])
    assert report["palm_position_m"]["median"] == pytest.approx(expected)


def test_a_live_recording_is_plotted_from_the_adapters_estimate_and_its_per_hand_validity(tmp_path, drawn):
    """``maghand live --record`` stores the estimate's validity per hand, (N, 1): the plot reads its first hand's
    column (it broadcast (N, 1) against (N,) into an N x N mask and failed); the invalid frame stays invalid."""
    from maghand.live.scoring import recorded_estimate
    from tests.test_exports import live_recording

    path, poses, valid = live_recording(tmp_path / "live.h5", n=60)
    rec = recording.load(path)
    assert rec.extras["estimate_valid"].shape == (60, 1)
    pose, held_valid = recorded_estimate(rec)
    np.testing.assert_array_equal(held_valid, valid)
    np.testing.assert_allclose(pose, poses)
    assert plot_main([str(path), "--out", str(tmp_path / "live.png")]) == 0
    assert drawn[-1][:3] == ["palm position (mm)", "finger angle (°)", "valid"]
