"""reproduce/compare.py's table of ratios to the 6-frame window bound: the refined medians on the bound's frames over
the bound's expected medians, computed here by hand."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compare():
    spec = importlib.util.spec_from_file_location("compare_script", ROOT / "reproduce" / "compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def entry(palm_m: float, fingers_deg: float, bound: bool = True) -> dict:
    scored = {
        "palm_position_m": {"median": palm_m, "p90": palm_m},
        "palm_rotation_deg": {"median": 1.0},
        "finger_angle_deg": {"median": fingers_deg},
    }
    out = {
        "estimators": {"refined": scored},
        # over all frames the medians differ: the ratio must use the bound's frames
        "on_classical_frames": {
            "refined": scored,
            "refined, lag 3": {k: {"median": v["median"] / 2, "p90": v["median"]} for k, v in scored.items()},
        },
    }
    if bound:
        out["bound_paper_metric"] = {
            "frame": {"palm_position_m": 1.0, "finger_angle_deg": 1.0},
            "window": {"palm_position_m": 0.0005, "finger_angle_deg": 1.25},
        }
    return out


def test_ratios_are_the_medians_on_the_bounds_frames_over_the_window_bound(compare):
    got = compare.window_ratios(entry(0.0006, 1.5))
    assert got == [f"{0.0006 / 0.0005:.2f}x", f"{1.5 / 1.25:.2f}x", f"{0.0003 / 0.0005:.2f}x", f"{0.75 / 1.25:.2f}x"]
    assert got[0] == "1.20x" and got[2] == "0.60x"


def test_a_session_without_a_bound_has_no_ratios(compare):
    assert compare.window_ratios(entry(0.0006, 1.5, bound=False)) == [None] * 4


def test_the_summary_carries_the_ratio_table(compare):
    report = {"classical_frames": 10, "sessions": {"paper evaluation": entry(0.0006, 1.5)}}
    text = compare.summary(report)
    assert "Against the 6-frame window bound" in text and "1.20x" in text
