"""The offline estimate's backward pass (maghand.live.hindsight) and its span in a chunk (maghand.live.chunked):
frames mirrored in time with their gaps, each frame's pose from the pass that explains it better by the margin."""

import types
from typing import Any

import numpy as np
import pytest

from maghand.io.recording import Recording, save
from maghand.live import chunked, hindsight
from maghand.live.hindsight import REVERSE_MARGIN


def test_frames_backward_keep_increasing_counters_and_device_times_with_their_gaps():
    sequence, device_us = np.array([7, 8, 10, 11]), np.array([100, 108, 125, 133])
    volts = np.arange(4.0)[:, None, None] * np.ones((4, 2, 32))
    seq, dev, back = hindsight.reversed_frames(sequence, device_us, volts)
    np.testing.assert_array_equal(seq, 18 - np.array([11, 10, 8, 7]))  # the last frame first, numbered 7
    assert list(np.diff(seq)) == [1, 2, 1] and list(np.diff(dev)) == [8, 17, 8]  # the gaps, in reverse order
    assert dev[0] == 100 and dev[-1] == 133 and seq[0] == 7 and seq[-1] == 11
    np.testing.assert_array_equal(back[:, 0, 0], [3.0, 2.0, 1.0, 0.0])
    empty = hindsight.reversed_frames(np.array([], int), np.array([], int), np.zeros((0, 2, 32)))
    assert [len(a) for a in empty] == [0, 0, 0]


def test_counters_and_times_of_32_bits_are_mirrored_without_wrapping():
    """A tracker's uint32 sequence numbers and microsecond times near 2^32 (71 minutes in) mirror to the same
    values and gaps: the sums are taken in 64 bits, not in the arrays' own type."""
    sequence = np.array([2**32 - 4, 2**32 - 3, 2**32 - 1], np.uint32)
    device_us = np.array([4_294_000_000, 4_294_008_333, 4_294_025_000], np.uint32)
    seq, dev, _ = hindsight.reversed_frames(sequence, device_us, np.zeros((3, 1, 32)))
    assert seq.dtype == np.int64 and dev.dtype == np.int64
    assert list(seq) == [2**32 - 4, 2**32 - 2, 2**32 - 1]
    assert list(dev) == [4_294_000_000, 4_294_016_667, 4_294_025_000]


def estimate_of(residual, x0: float, records: bool = True) -> dict[str, Any]:
    n = len(residual)
    pose = np.zeros((n, 32))
    pose[:, 0] = x0 + np.arange(n)
    return {
        "pose": pose,
        "valid": np.arange(n) % 2 == 0,
        "residual": np.asarray(residual, float),
        "position_std_m": np.full(n, x0),
        "records": [{"k": k, "x0": x0} for k in range(n)] if records else [],
        "hand": "left" if x0 == 0 else "right",
    }


def test_the_backward_pose_is_kept_where_it_explains_the_frame_better_by_more_than_the_margin():
    """At exactly the margin the forward pose stays, just past it the backward one; a forward frame without a
    residual gives way to any finite backward one, a backward frame without one never wins; poses, validity,
    residual, deviation and records taken together; the forward pass's hand; the count of backward frames."""
    forward = estimate_of([1.0, 1.0, 1.0, np.nan, 2.0, np.nan], 0.0)
    behind = [1.0 - REVERSE_MARGIN, 1.0 - REVERSE_MARGIN - 1e-6, 0.2, 5.0, np.nan, np.nan]
    backward = estimate_of(behind, 100.0)
    wins = hindsight.backward_wins(forward, backward)
    assert list(wins) == [False, True, True, True, False, False]
    out = hindsight.merge(forward, backward)
    np.testing.assert_array_equal(out["pose"][:, 0], np.where(wins, 100.0, 0.0) + np.arange(6))
    np.testing.assert_array_equal(out["valid"], np.arange(6) % 2 == 0)  # both passes' flags are these here
    np.testing.assert_array_equal(out["residual"], np.where(wins, behind, forward["residual"]))
    np.testing.assert_array_equal(out["position_std_m"], np.where(wins, 100.0, 0.0))
    assert [r["x0"] for r in out["records"]] == [100.0 if w else 0.0 for w in wins]
    assert out["hand"] == "left" and out["backward_frames"] == 3
    assert forward["pose"][1, 0] == 1.0  # the inputs are not changed
    without = hindsight.merge(estimate_of([1.0, 1.0], 0.0, records=False), estimate_of([0.1, 0.1], 9.0, False))
    assert without["records"] == [] and without["backward_frames"] == 2
    only_forward = hindsight.merge(estimate_of([1.0, 1.0], 0.0), estimate_of([0.1, 0.1], 9.0, records=False))
    assert [r["x0"] for r in only_forward["records"]] == [0.0, 0.0]  # the forward pass's records kept whole


def test_residuals_given_as_a_list_with_none_are_frames_without_a_residual():
    """An estimate whose residuals are a list with None (a frame the fit gave no residual) is read as NaN: the
    backward pass wins there with any finite residual and never where its own is None."""
    forward = estimate_of([1.0, 1.0, 1.0], 0.0)
    backward = estimate_of([0.5, 0.5, 0.5], 9.0)
    forward["residual"], backward["residual"] = [1.0, None, 1.0], [0.5, 0.5, None]
    assert list(hindsight.backward_wins(forward, backward)) == [True, True, False]


def test_a_pass_backward_is_put_in_time_order():
    backward = estimate_of([1.0, 2.0, 3.0], 0.0)
    out = hindsight.in_time_order(backward)
    np.testing.assert_array_equal(out["residual"], [3.0, 2.0, 1.0])
    np.testing.assert_array_equal(out["pose"][:, 0], [2.0, 1.0, 0.0])
    assert [r["k"] for r in out["records"]] == [2, 1, 0] and out["hand"] == "left"
    np.testing.assert_array_equal(backward["residual"], [1.0, 2.0, 3.0])  # the pass itself untouched


N = 10


class TwoWay:
    """A LiveEstimator stand-in for the chunk's two passes: one refined hand (no hypotheses: a counter) whose
    frame k's residual is 1, but 0.5 in the backward pass (``pass_``) on the frames in ``better``; palm x is k."""

    def __init__(self, better: set[int]) -> None:
        self.better, self.calls, self.pass_ = better, [], "forward"
        refined = types.SimpleNamespace(frame_count=0)
        self.hands = [types.SimpleNamespace(refined=refined)]

    def filter_states(self) -> list:
        return [None]

    def estimate_frame(self, sequence, device_us, volts, arrival_s):
        frame = int(volts[0, 0])  # the voltages carry the frame's index
        self.calls.append((sequence, device_us, frame, self.hands[0].refined.frame_count))
        self.hands[0].refined.frame_count += 1
        residual = 0.5 if (self.pass_ == "backward" and frame in self.better) else 1.0
        pose = np.zeros(32)
        pose[0], pose[3] = frame, 1.0
        record = {"valid": True, "residual": residual, "position_std_m": 1e-3, "hand": "right", "seq": sequence}
        return [record], pose, None


def indexed_recording(tmp_path):
    """A saved recording of N frames whose voltages carry each frame's index (TwoWay reads it back)."""
    volts = np.arange(N, dtype=float)[:, None, None] * np.ones((N, 1, 32))
    pose = np.zeros((N, 32))
    pose[:, 3] = 1.0
    rec = Recording(np.arange(N) / 100, volts, pose, np.zeros(N, bool), None, {"hand": "right", "source": "test",
                    "marker_frequencies_hz": [1000.0], "coil_pitch_m": 0.02, "coil_radius_m": 0.005})  # fmt: skip
    return save(rec, tmp_path / "r.h5")


def test_a_chunk_in_hindsight_runs_backward_from_its_warm_up_after_and_keeps_the_better_frames(monkeypatch, tmp_path):
    """estimate_span(hindsight=True): forward over [first, stop), then backward over [start, backward_stop) in
    reverse order (the frames after ``stop`` its warm-up), the counter at n - backward_stop as the backward pass
    from the recording's end has it; frames [start, stop) kept, backward where it explains them better."""
    path = indexed_recording(tmp_path)
    live = TwoWay(better={4, 5})
    passes = iter(["forward", "backward"])

    def worker(spec, carried):
        live.pass_ = next(passes)
        live.hands[0].refined.frame_count = 0
        return live

    monkeypatch.setattr(chunked, "_worker_estimator", worker)
    out = chunked.estimate_span(None, path, 1, 3, 6, chunked.Carried("right", 1.0, 0), True, 0, True, 8, N)  # type: ignore[arg-type]
    frames = [c[2] for c in live.calls]
    assert frames == [1, 2, 3, 4, 5] + [7, 6, 5, 4, 3]  # forward from the warm-up; backward from frame 7 (stop 8)
    assert [c[3] for c in live.calls][5] == N - 8  # the backward counter: as from the recording's end
    backward_seq = [c[0] for c in live.calls[5:]]
    assert backward_seq == sorted(backward_seq)  # counters still increase
    np.testing.assert_array_equal(out["pose"][:, 0], [3, 4, 5])
    np.testing.assert_array_equal(out["residual"], [1.0, 0.5, 0.5])  # frames 4 and 5 from the backward pass
    assert out["backward_frames"] == 2 and len(out["records"]) == 3
    live.calls.clear()
    passes = iter(["forward"])
    out = chunked.estimate_span(None, path, 1, 3, 6, chunked.Carried("right", 1.0, 0), True, 0, False)  # type: ignore[arg-type]
    assert [c[2] for c in live.calls] == [1, 2, 3, 4, 5] and "backward_frames" not in out  # no hindsight: forward
    with pytest.raises(StopIteration):
        next(passes)
    passes = iter(["forward"])
    span = (None, path, 1, 3, 6, chunked.Carried("right", 1.0, 0), True, 0, True)
    for stops in ((None, N), (8, None), (5, N)):  # no backward stop, no length, a stop before the span's end
        with pytest.raises(ValueError, match="backward_stop >= stop"):
            chunked.estimate_span(*span, *stops)  # type: ignore[arg-type]
        passes = iter(["forward"])


class ChoosingTwoWay(TwoWay):
    """TwoWay whose refined hand chooses its side and size itself (it has ``hypotheses``): no counter is set."""

    def __init__(self, better: set[int]) -> None:
        super().__init__(better)
        self.hands[0].refined.hypotheses = {}


class TaggingLag:
    """maghand.live.lag.FixedLag stood in: each record given back ``lag`` frames later, marked with the lag."""

    def __init__(self, lag: int) -> None:
        self.lag, self.held = lag, []

    def push(self, records, states):
        self.held.append({**records[0], "lag_frames": self.lag})
        return [(self.held.pop(0),)] if len(self.held) > self.lag else []

    def flush(self):
        out, self.held = [(r,) for r in self.held], []
        return out


@pytest.mark.parametrize("kind", [TwoWay, ChoosingTwoWay])
def test_both_passes_of_a_chunk_in_hindsight_get_the_choice_and_the_options(kind, monkeypatch, tmp_path):
    """From the recording's first frame, a span in hindsight knows the side and size already: both passes are built
    for the carried choice, a one-side estimator's counters start at the carried phase forward and at n -
    backward_stop backward (an estimator that chooses itself keeps its own), and ``records`` and ``lag`` reach both
    passes (no records at all without them; every record lagged with them)."""
    path = indexed_recording(tmp_path)
    live = kind(better={1, 2})
    live.filter_states = lambda: [types.SimpleNamespace()]  # type: ignore[method-assign]
    built: list = []

    def worker(spec, carried):
        built.append(carried)
        live.pass_ = "forward" if len(built) % 2 else "backward"
        live.hands[0].refined.frame_count = 100  # as built
        return live

    monkeypatch.setattr(chunked, "_worker_estimator", worker)
    monkeypatch.setattr(chunked, "FixedLag", TaggingLag)
    carried = chunked.Carried("left", 1.1, 5)
    out = chunked.estimate_span(None, path, 0, 0, 4, carried, False, 0, True, 6, N)  # type: ignore[arg-type]
    assert built == [carried, carried]
    counters = [c[3] for c in live.calls]
    if kind is TwoWay:
        assert counters[0] == 5 and counters[4] == N - 6  # forward from the phase, backward as from the end
    else:
        assert counters[0] == 100 and counters[4] == 100
    assert out["records"] == [] and out["backward_frames"] == 2
    live.calls.clear()
    lagged = chunked.estimate_span(None, path, 0, 0, 4, carried, True, 2, True, 6, N)["records"]  # type: ignore[arg-type]
    assert len(lagged) == 4 and all(r.get("lag_frames") == 2 for r in lagged)
