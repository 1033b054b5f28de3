"""Mutation score of the modules a user's data flows through (issue 39's list) with a real mutation tool (mutmut),
beside benchmarks/mutants.py.

    python benchmarks/mutation_score.py                       # every listed module but those of ALONE
    python benchmarks/mutation_score.py --modules maghand/net/layers.py   # ALONE's, each on its own
    python benchmarks/mutation_score.py --modules maghand/metrics.py maghand/angles.py
    python benchmarks/mutation_score.py --survivors           # also print each surviving mutant's diff

mutmut (``pip install mutmut``) makes every mutant it knows of each function (operators, constants,
comparisons, arguments, returns) and runs the tests that cover the function against it. This script copies
the code and the tests that the modules' tests need to a temporary folder, writes mutmut's configuration
there (the repository's own pyproject.toml is not touched), runs ``mutmut run`` and prints the score per
module: killed / (killed + survived), with timeouts counted as killed and mutants no test covers listed
apart. Surviving mutants are triaged in benchmarks/mutation.md. Not part of CI: it takes minutes per module.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Each module and the test modules of its own part (the tests mutmut may run against its mutants).
MODULES = {
    "maghand/metrics.py": ("tests/test_metrics.py", "tests/test_bounds_metric.py"),
    "maghand/angles.py": ("tests/test_metrics.py", "tests/test_dataset.py"),
    "maghand/pose.py": ("tests/test_layout.py", "tests/test_metrics.py"),
    "maghand/layout.py": ("tests/test_layout.py",),
    "maghand/io/protocol.py": ("tests/test_live_protocol.py",),
    "maghand/io/frames.py": ("tests/test_live_protocol.py", "tests/test_frame_faults.py", "tests/test_adapter.py"),
    "maghand/io/demodulate.py": ("tests/test_live_protocol.py",),
    "maghand/classical/posefit.py": ("tests/test_classical.py",),
    "maghand/classical/calibrate.py": ("tests/test_calibration.py", "tests/test_selfcal.py"),
    "maghand/sim/symmetry.py": ("tests/test_augment.py",),
    "maghand/net/preprocess.py": ("tests/test_preprocess.py",),
    # issue 39's list: every module a user's data flows through
    "maghand/live/lag.py": ("tests/test_live_lag.py",),
    "maghand/live/plausibility.py": ("tests/test_plausibility.py",),
    "maghand/live/consistency.py": (
        "tests/test_consistency.py",
        "tests/test_edges_consistency.py",
        "tests/test_consistency_schedule.py",
    ),
    "maghand/live/lsl.py": ("tests/test_lsl.py", "tests/test_edges_time.py"),
    "maghand/live/offline.py": ("tests/test_edges_time.py", "tests/test_live_lag.py"),
    "maghand/live/autocal.py": ("tests/test_autocal.py", "tests/test_edges_autocal.py"),
    "maghand/live/settings.py": ("tests/test_edges_live.py", "tests/test_api.py", "tests/test_edges_live_settings.py"),
    "maghand/live/window.py": ("tests/test_live_protocol.py", "tests/test_edges_live.py"),
    "maghand/live/estimate.py": ("tests/test_edges_live.py", "tests/test_adapter.py", "tests/test_edges_live_paths.py"),
    "maghand/live/markers.py": ("tests/test_edges_live.py", "tests/test_adapter.py", "tests/test_edges_live_paths.py"),
    "maghand/live/outputs.py": ("tests/test_edges_live.py", "tests/test_adapter.py", "tests/test_edges_live_paths.py"),
    "maghand/live/session.py": ("tests/test_edges_live.py", "tests/test_api.py", "tests/test_edges_live_paths.py"),
    "maghand/live/source.py": ("tests/test_edges_live.py", "tests/test_adapter.py", "tests/test_edges_live_paths.py"),
    "maghand/live/startup.py": ("tests/test_adapter.py", "tests/test_edges_live.py", "tests/test_edges_live_paths.py"),
    "maghand/live/labels.py": ("tests/test_edges_live.py", "tests/test_edges_live_settings.py"),
    "maghand/live/api.py": ("tests/test_api.py", "tests/test_edges_live.py", "tests/test_edges_live_paths.py"),
    "maghand/exports/__init__.py": ("tests/test_exports.py", "tests/test_edges_exports.py"),
    "maghand/exports/bvh.py": ("tests/test_exports.py", "tests/test_edges_exports.py"),
    "maghand/exports/c3d.py": ("tests/test_exports.py", "tests/test_edges_exports.py"),
    "maghand/exports/table.py": ("tests/test_exports.py", "tests/test_edges_exports.py"),
    "maghand/report.py": ("tests/test_report.py", "tests/test_edges_report.py"),
    "maghand/io/clock.py": ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    "maghand/io/timeline.py": ("tests/test_edges_time.py", "tests/test_exports.py"),
    "maghand/io/outputs.py": ("tests/test_outputs.py",),
    "maghand/io/safe.py": ("tests/test_io_safe.py", "tests/test_edges_io.py"),
    "maghand/io/hdf5.py": ("tests/test_weights.py", "tests/test_edges_weights.py", "tests/test_edges_recording.py"),
    "maghand/io/recording.py": ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    "maghand/io/streaming.py": ("tests/test_recording_faults.py", "tests/test_edges_time.py"),
    "maghand/io/serial_link.py": (
        "tests/test_serial_link.py",
        "tests/test_used_before_set.py",
        "tests/test_adapter.py",
    ),
    "maghand/net/weights.py": ("tests/test_weights.py", "tests/test_edges_weights.py"),
    "maghand/net/generalist.py": ("tests/test_generalist.py",),
    # keras stood in by numpy (the tests' numpy_layers); run it alone: its trampolined layers break every test
    # that builds a real Keras model (Keras' Operation.__new__ reads the first named argument of __init__)
    "maghand/net/layers.py": ("tests/test_layers_parts.py",),
    "maghand/net/run.py": ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    "maghand/net/derived.py": (
        "tests/test_derived_parts.py",
        "tests/test_edges_trust.py",
        "tests/test_model_trust.py",
        "tests/test_runtimes.py",
    ),
    "maghand/classical/lm.py": (  # run as plain Python (COMPILED): the refined estimator's sessions take minutes so
        "tests/test_refined.py::test_the_compiled_normal_equations_are_the_costs_derivatives",
        "tests/test_lm_parts.py",
        "tests/test_filter.py",
        "tests/test_coupling_model.py",
    ),
    "maghand/forward/device.py": (
        "tests/test_device.py",
        "tests/test_edges_device.py",
        "tests/test_edges_device_paths.py",
    ),
    "maghand/forward/hand.py": ("tests/test_hand.py", "tests/test_forward.py", "tests/test_edges_forward.py"),
    "maghand/forward/model.py": (
        "tests/test_edges_device_paths.py",
        "tests/test_forward.py",
        "tests/test_edges_forward.py",
        "tests/test_coupling_model.py",
    ),
    "maghand/forward/physics.py": ("tests/test_physics.py", "tests/test_forward.py"),
    "maghand/forward/kernels.py": (  # run as plain Python (COMPILED)
        "tests/test_forward.py",
        "tests/test_coupling_model.py",
        "tests/test_edges_consistency.py",
        "tests/test_lm_parts.py",
        "tests/test_kernels_parts.py",
    ),
    # the trust code with TensorFlow stood in (test_model_trust.py's real loads, TensorFlow in mutmut's parent
    # process, hang its forked children: they run in the suite)
    "maghand/net/estimator.py": ("tests/test_estimator_parts.py", "tests/test_edges_trust.py"),
    "maghand/classical/selfcal.py": (
        "tests/test_selfcal.py",
        "tests/test_edges_selfcal.py",
        "tests/test_selfcal_errors.py",
        "tests/test_selfcal_quick.py",
    ),
    "maghand/classical/refined.py": (
        "tests/test_refined.py",
        "tests/test_refined_budget.py",
        "tests/test_refined_settle.py",
        "tests/test_refined_frame_motion.py",
        "tests/test_hand_selection_schedule.py",
        "tests/test_refined_filter_schedule.py",
        "tests/test_filter.py",
    ),
    # the refined estimator's parts in their own modules, and the calibration's coverage and guide
    "maghand/classical/filter.py": (
        "tests/test_filter.py",
        "tests/test_refined_frame_motion.py",
        "tests/test_refined_filter_schedule.py",
    ),
    "maghand/classical/handsize.py": (
        "tests/test_handsize.py",
        "tests/test_handsize_parts.py",
        "tests/test_refined_parts.py",
        "tests/test_hand_selection_schedule.py",
    ),
    "maghand/classical/inverse.py": (
        "tests/test_classical.py",
        "tests/test_edges_consistency.py",
        "tests/test_marker_model.py",
        "tests/test_marker_inverse.py",
    ),
    "maghand/classical/ik.py": ("tests/test_classical.py", "tests/test_classical_ik.py"),
    "maghand/classical/smoothing.py": ("tests/test_smoothing.py", "tests/test_live_lag.py"),
    "maghand/classical/coverage.py": ("tests/test_coverage.py",),
    "maghand/live/guide.py": ("tests/test_coverage.py", "tests/test_guide_schedule.py"),
    "maghand/live/hindsight.py": ("tests/test_hindsight.py", "tests/test_edges_live_paths.py"),
    "maghand/live/scoring.py": ("tests/test_edges_scoring.py", "tests/test_edges_two_hands.py"),
    "maghand/live/estimate_output.py": ("tests/test_edges_scoring.py",),
    "maghand/live/chunked.py": ("tests/test_edges_time.py", "tests/test_hindsight.py"),
    "maghand/live/summary.py": ("tests/test_edges_summary.py",),
    # the recorder (issue 39: the live recording path)
    "maghand/record/align.py": ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    "maghand/record/client.py": (
        "tests/test_record_client_loops.py",
        "tests/test_edges_record.py",
        "tests/test_recorder_parts.py",
    ),
    "maghand/record/server.py": (
        "tests/test_record_server_loops.py",
        "tests/test_edges_record.py",
        "tests/test_record_server.py",
    ),
    "maghand/record/wire.py": ("tests/test_wire.py", "tests/test_edges_record.py", "tests/test_record_server.py"),
    "maghand/record/importers.py": (
        "tests/test_importers_parts.py",
        "tests/test_edges_record.py",
        "tests/test_recorder_parts.py",
    ),
    "maghand/record/optitrack.py": (
        "tests/test_optitrack_parts.py",
        "tests/test_natnet_source.py",
        "tests/test_edges_record.py",
        "tests/test_recorder_parts.py",
    ),
    "maghand/record/leap.py": ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    "maghand/record/emulators.py": (
        "tests/test_record_emulator_loops.py",
        "tests/test_edges_record.py",
        "tests/test_used_before_set.py",
    ),
}
#: What the copied tests read besides the package and the tests.
ALSO_COPY = ("configs", "models/general", "models/paper", "results", "docs", "reproduce", "README.md")


#: Modules with numba-compiled functions. mutmut leaves every decorated function alone, so the copy mutmut works
#: on has their ``@njit`` decorators taken off: the functions run as plain Python (as under NUMBA_DISABLE_JIT,
#: the same arithmetic, slower) and mutmut mutates them like any other.
COMPILED = ("maghand/forward/kernels.py", "maghand/classical/lm.py")
#: Modules mutmut must run on their own: net/layers' trampolined layers break every other test that builds a real
#: Keras model (Keras' Operation.__new__ reads the first named argument of __init__, and a trampoline has none).
ALONE = ("maghand/net/layers.py",)
_NJIT = re.compile(r"^@njit(\(.*\))?\n", re.M)


def without_compilation(source: str) -> str:
    """``source`` with its ``@njit`` decorator lines removed (each on a line of its own, as the project writes them)."""
    return _NJIT.sub("", source)


def prepare(tree: Path, modules: list[str]) -> None:
    """A copy of the repository with mutmut's configuration for ``modules`` in its pyproject.toml."""
    for name in ("maghand", "tests", "benchmarks", *ALSO_COPY, "pyproject.toml"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, tree / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        elif src.exists():
            (tree / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, tree / name)
    for module in set(COMPILED) & set(modules):
        path = tree / module
        path.write_text(without_compilation(path.read_text()))
    tests = sorted({t for m in modules for t in MODULES[m] if (ROOT / t.split("::")[0]).exists()})
    config = "\n".join(
        [
            "",
            "[tool.mutmut]",
            'source_paths = ["maghand"]',
            f"only_mutate = {json.dumps(modules)}",
            f"pytest_add_cli_args_test_selection = {json.dumps(tests)}",
            f"also_copy = {json.dumps(list(ALSO_COPY))}",
            'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-n", "0", "-m", "not slow"]',
            "",
        ]
    )
    with open(tree / "pyproject.toml", "a") as f:
        f.write(config)


#: Tests that run TensorFlow ops in the test process itself: mutmut forks that process once per mutant, and
#: TensorFlow's thread pools, made before the fork, leave the child waiting on them for ever (each such mutant
#: then runs into mutmut's timeout: minutes each). Left out like the slow ones; their modules' other tests stay.
FORK_UNSAFE = (
    "tests/test_recording_faults.py::test_evaluate_refuses_what_it_cannot_score_before_writing",
    # Keras models built in the test (test_edges_weights.py's stand-in tests cover the same code without them)
    "tests/test_edges_weights.py::test_write_weights_stores_each_distinct_array_once_under_its_digest",
    "tests/test_edges_weights.py::test_an_array_of_another_shape_is_refused_even_with_as_many_values",
    "tests/test_weights.py::test_the_generalist_trunk_is_stored_once_and_read_back_exactly",
    "tests/test_weights.py::test_a_weights_file_that_lacks_a_place_or_is_not_one_is_named",
)


def leave_out_slow_tests(tree: Path, max_seconds: float) -> list[str]:
    """mutmut's test statistics (mutants/mutmut-stats.json) without the tests that took over ``max_seconds``
    (end-to-end adapter sessions, trainings: minutes each, times every mutant they cover) and the FORK_UNSAFE
    ones; the tests left out, by name. Each module's own fast tests still run against its mutants."""
    path = tree / "mutants" / "mutmut-stats.json"
    stats = json.loads(path.read_text())
    slow = sorted(
        t for t, seconds in stats["duration_by_test"].items() if seconds > max_seconds or t.split("[")[0] in FORK_UNSAFE
    )
    stats["tests_by_mangled_function_name"] = {
        name: [t for t in tests if t not in slow] for name, tests in stats["tests_by_mangled_function_name"].items()
    }
    path.write_text(json.dumps(stats))
    return slow


def results(tree: Path) -> dict[str, str]:
    """mutmut's verdict of every mutant, by name (``maghand.metrics.x_palm_error__mutmut_3``)."""
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=tree, capture_output=True, text=True
    )
    verdicts = {}
    for line in out.stdout.splitlines():
        match = re.match(r"\s*([\w.]+__mutmut_\d+): (.+)$", line)
        if match:
            verdicts[match.group(1)] = match.group(2).strip()
    return verdicts


#: Kinds of survivor recognised from the diff alone, with the reason each is not a bug the suite should catch.
KINDS = (
    (
        "dtype",
        "equivalent: the dtype argument dropped or None where the values are float64 already or the "
        "arithmetic that follows makes them so (numbers in, the same numbers out)",
    ),
    (
        "message",
        "message wording only: what is refused or counted is tested; the words are tested where a user "
        "relies on them (the file, key and value named)",
    ),
)


#: Survivors triaged by hand: (where: a prefix of the mutant's name, what: a text in the mutated line, why it is
#: equivalent or not worth a test). Checked against each run's survivors; an unmatched survivor is listed apart.
#: A data table: its entries are alike in shape.
HAND = (
    ("maghand.angles.x_wrap_degrees", "- 180.0, 360.0", "equivalent: (a - 180) mod 360 = (a + 180) mod 360"),
    (
        "maghand.pose.x_canonical_quaternions",
        "<= 0",
        "equivalent: at w = 0, q and -q are the same rotation and both satisfy the contract w >= 0",
    ),
    ("maghand.sim.symmetry.xǁSymmetryǁinverse", "Symmetry(-self.quarters, )", "equivalent: mirror defaults to False"),
    ("maghand.sim.symmetry.x_transform_pose", "dtype=float, )", "equivalent: np.array copies by default"),
    ("maghand.io.frames.x_raw_block_problem", "shape[+1]", "equivalent: a raw block is (32, n), axis 1 is -1"),
    (
        "maghand.io.frames.x_raw_block_problem",
        ">= 1e-6",
        "equivalent in practice: an off-bin distance of exactly "
        "1e-6 bins is not reachable from integer rates and lengths",
    ),
    (
        "maghand.io.frames.xǁFrameAccountingǁ__init__",
        "= 1",
        "equivalent: overwritten by the first accepted frame before any gap is computed",
    ),
    (
        "maghand.io.frames.xǁFrameAccountingǁ__init__",
        "_packets_at_last_accepted = None",
        "equivalent: set by the first accepted frame before it is read",
    ),
    ("maghand.io.frames.xǁFrameAccountingǁ_check_clock", "_clock_moving = None", "equivalent: None is falsy"),
    (
        "maghand.io.frames.xǁFrameAccountingǁ_check_clock",
        "device_step <= 0",
        "equivalent: a zero step returns earlier, as a stall",
    ),
    (
        "maghand.io.frames.xǁFrameAccountingǁaccepted",
        "SEQUENCE_MODULUS",
        "equivalent in practice: the threshold "
        "between a gap and a restart moves within [2^32 / 3, 2^31] frames (4 to 7 months at 120 Hz)",
    ),
    (
        "maghand.io.frames.xǁFrameAccountingǁarrived",
        "SEQUENCE_MODULUS",
        "equivalent in practice: the threshold "
        "between a gap and a restart moves within [2^32 / 3, 2^31] frames (4 to 7 months at 120 Hz)",
    ),
    (
        "maghand.io.protocol.xǁCobsFrameDecoderǁ_decode",
        ">= MAX_PACKET",
        "equivalent: the longest valid encoding "
        "is a byte below the limit (tested), so no valid packet has exactly its length",
    ),
    (
        "maghand.io.protocol.xǁCobsFrameDecoderǁ_decode",
        "/ 254 + 2",
        "equivalent: an integer length compared with the limit plus a fraction below 1 gives the same answer",
    ),
    (
        "maghand.io.protocol.xǁCobsFrameDecoderǁ_decode",
        "HEADER.size - CRC.size",
        "equivalent: a body between the two lengths fails the CRC check that follows and is counted the same",
    ),
    (
        "maghand.classical.calibrate.x_fit_slopes",
        "(n + 2)",
        "equivalent within resolution: n +- 2 degrees of "
        "freedom change the standard error by < 1 % at the 300+ frames a calibration needs",
    ),
    ("maghand.classical.calibrate.x_fit_slopes", "(n - 3)", "equivalent within resolution (as n + 2)"),
    (
        "maghand.classical.calibrate.x_factor_gains",
        "slope >= 0",
        "equivalent: a slope is 1 / a finite reverse slope, never exactly 0",
    ),
    ("maghand.classical.calibrate.x_factor_gains", "if usable.all()", "message only: whether a warning is logged"),
    (
        "maghand.classical.calibrate.x_factor_gains",
        "slope_se, 2.0",
        "equivalent: the placeholder is masked by the outer np.where",
    ),
    (
        "maghand.classical.calibrate.x_factor_gains",
        "design[-1, m:] = 2.0",
        "equivalent: 2 sum(log a) = 0 is the same gauge",
    ),
    ("maghand.classical.calibrate.x_factor_gains", "1001.0", "equivalent: only the gauge row's stiffness"),
    ("maghand.classical.calibrate.x_factor_gains", "sqrt_w[:, 0], )", "equivalent: rcond=None is numpy's default"),
    (
        "maghand.classical.calibrate.x_factor_gains",
        "np.clip(np.diag(covariance), None, None)",
        "equivalent: the diagonal of a pseudo-inverse Gram matrix is never negative",
    ),
    (
        "maghand.classical.calibrate.x_factor_gains",
        "> 1",
        "equivalent in practice: a channel that passed the spread check has a weight (s / se)^2 of 10^4 or more",
    ),
    (
        "maghand.classical.calibrate.x_calibrate",
        "spread <= MIN",
        "equivalent in practice: a spread exactly 5 noise sigmas is not reachable from simulated or recorded voltages",
    ),
    (
        "maghand.classical.calibrate.x_calibrate",
        "weak.mean() >= 0.5",
        "boundary at exactly half the 224 channels weak: not tested (112 weak channels of a real motion is chance)",
    ),
    (
        "maghand.classical.calibrate.x_calibrate",
        "np.where(None, 1.0, slope)",
        "equivalent: weak channels also get an infinite standard error, so their slope carries no weight",
    ),
    ("maghand.classical.calibrate.x_calibrate", "np.where(weak, 2.0, slope)", "equivalent: as above, no weight"),
    (
        "maghand.classical.calibrate.x_check_signal",
        ">= noise_v",
        "equivalent in practice: a channel's spread exactly the noise sigma",
    ),
    (
        "maghand.classical.calibrate.x_check_signal",
        "<= 0.5",
        "boundary at exactly 112 of 224 channels changing: not tested",
    ),
    # issue 39's modules
    # the live adapter's parts (fourth round, benchmarks/mutation.md)
    (
        "maghand.live.lsl.x_nominal_rate_hz",
        "period >= 0",
        "equivalent: unreachable, distinct sorted times have a positive median step",
    ),
    ("maghand.live.lsl.x_nominal_rate_hz", "return 1.0", "equivalent: unreachable (as period >= 0)"),
    ("maghand.live.lsl.x_nominal_rate_hz", "dtype=None", "equivalent: the steps are divided as floats either way"),
    ("maghand.live.lsl.x_nominal_rate_hz", "device_times_s, )", "equivalent: as dtype=None"),
    ("maghand.live.lsl.x_nominal_rate_hz", "rate > 10", "equivalent: at exactly 10 Hz both branches give 10.0"),
    (
        "maghand.live.lsl.xǁPoseOutletǁemit",
        "<= RATE_FRAMES",
        "equivalent: the extra time is stored after the outlet opened",
    ),
    ("maghand.live.lsl.xǁPoseOutletǁ__init__", "6", "equivalent: 6 clock pairs give the same median offset as 5"),
    (
        "maghand.live.window.xǁFrameWindowǁ__init__",
        '_last_seq: int | None = ""',
        "equivalent: the first push resets it",
    ),
    ("maghand.live.window.xǁFrameWindowǁpush", "/ 2", "equivalent: 2**32 / 2 is 2**31 exactly"),
    (
        "maghand.live.offline.x_estimate_recording",
        "dtype=None",
        "equivalent: run_frames takes int() of each sequence and device time",
    ),
    ("maghand.live.labels.x_labelled_windows", "dtype=None", "equivalent: differs only at a uint32 counter's wrap"),
    ("maghand.report.x_rounded", "value != 1", "equivalent: 1.0 (and 0.0) to six significant digits is itself"),
    (
        "maghand.live.plausibility.x_output_warnings",
        ">= QUATERNION_NORM_TOLERANCE",
        "equivalent: |norm - 1| near 1 is a multiple of 2^-53, never exactly the double 1e-3",
    ),
    ("maghand.io.safe.x_read_text", '"UTF-8"', "equivalent: Python's codec names are case-insensitive"),
    (
        "maghand.io.safe.x__construct_int",
        'lstrip("XX+XX")',
        "equivalent: lstrip takes a set of characters, and an integer YAML resolved holds no X",
    ),
    (
        "maghand.io.safe.x__expanded_size",
        "on_path.discard(None)",
        "equivalent: a finished node is in sizes, which is checked before on_path",
    ),
    (
        "maghand.io.safe.x__expanded_size",
        "id(None) not in sizes",
        "equivalent: a child already sized is skipped when popped (each edge still pushed once: linear)",
    ),
    (
        "maghand.io.safe.x_parse_yaml",
        "[0][:81]",
        "equivalent in practice: the only YAMLError of the loader's construction is the reader's unacceptable "
        "character, whose first line is 67 characters",
    ),
    (
        "maghand.io.safe.x_parse_yaml",
        "(where is not None) or True",
        "not reached: every YAML error found (syntax, undefined alias, second document, unknown tag) has a mark",
    ),
    (
        "maghand.io.safe.x_parse_yaml",
        'getattr(err, "problem_mark", )',
        "not reached: every YAML error found has a mark, so the default is never taken",
    ),
    (
        "maghand.io.safe.x_parse_yaml",
        'getattr(err, "problem", )',
        "not reached: every YAML error found names its problem, so the default is never taken",
    ),
    ("maghand.io.safe.x_parse_yaml", 'else "XXXX"', "not reached: as above, every YAML error found has a mark"),
    (
        "maghand.io.safe.x_parse_yaml",
        "str(None).splitlines()[0]",
        "not reached: every YAML error found names its problem",
    ),
    ("maghand.io.safe.x_parse_yaml", "splitlines()[1]", "not reached: every YAML error found names its problem"),
    (
        "maghand.io.timeline.x_regular",
        "np.any(None)",
        "equivalent: non-increasing times give non-increasing slots, refused by the slots' check that follows",
    ),
    ("maghand.io.timeline.x_regular", "steps < 0", "equivalent: as np.any(None), a zero step is refused by the slots"),
    (
        "maghand.live.consistency.xǁFieldConsistencyǁreset",
        '_previous = ""',
        "equivalent: read only while a state is tracked; the first check after a reset sets it to None",
    ),
    ("maghand.live.consistency.xǁFieldConsistencyǁprepare", "_grid = None", "equivalent: the cache only"),
    (
        "maghand.live.consistency.xǁFieldConsistencyǁprepare",
        "reshape(-2",
        "equivalent: numpy (2.4) infers a dimension given as any negative number",
    ),
    (
        "maghand.live.consistency.xǁFieldConsistencyǁprepare",
        '"CJ,CJ->C"',
        "equivalent: einsum's subscripts may be capitals",
    ),
    (
        "maghand.classical.calibrate.x_calibrate",
        "[int(None) for j",
        "not exercised: no test recording leaves a whole "
        "coil unexcited (markers left unexcited by the paper motion are tested)",
    ),
    # exports (mexport)
    ("maghand.exports.x_poses_of", "np.ones(rec.n_frames, None)", "equivalent: _finite_valid casts it to bool"),
    ("maghand.exports.x_poses_of", "np.ones(rec.n_frames, )", "equivalent: _finite_valid casts it to bool"),
    ("maghand.exports.x_poses_of", "reshape(rec.n_frames, -2)", "equivalent: numpy infers any negative dimension"),
    (
        "maghand.exports.x__finite_valid",
        "np.asarray(valid, None) &",
        "equivalent: its callers pass bool (Recording casts valid; estimate flags are compared > 0)",
    ),
    (
        "maghand.exports.x__finite_valid",
        "np.asarray(valid, ) &",
        "equivalent: its callers pass bool (Recording casts valid; estimate flags are compared > 0)",
    ),
    ("maghand.exports.x_held", "np.arange(len(valid)), -2)", "equivalent: any negative marks 'no valid frame yet'"),
    (
        "maghand.exports.x_held",
        "index[index <= 0] =",
        "equivalent: index 0 arises only where frame 0 is valid, and then the first valid frame is 0 anyway",
    ),
    (
        "maghand.exports.x_held",
        "index[index < 1] =",
        "equivalent: index 0 arises only where frame 0 is valid, and then the first valid frame is 0 anyway",
    ),
    ("maghand.exports.bvh.x_local_rotations", "1 + s : 17 : 3", "equivalent: the slice stops at the axis' 16"),
    ("maghand.exports.bvh.x_local_rotations", "swapaxes(parent, -1, +2)", "equivalent: parent is 4-D, axis 2 is -2"),
    (
        "maghand.exports.bvh.x_euler_zxy_deg",
        "cos_x <= 1e-9",
        "equivalent: at cos x = 1e-9 exactly both branches give the same matrix to 1e-9",
    ),
    ("maghand.exports.bvh.x_motion", "reshape(len(poses), -2)", "equivalent: numpy infers any negative dimension"),
    ("maghand.exports.c3d.x_hand_points_m", "reshape(n, -2, 3)", "equivalent: numpy infers any negative dimension"),
    (
        "maghand.exports.c3d.x_write_c3d",
        "np.asarray(valid, None)",
        "equivalent: valid is only a condition of np.where, where 0/1 and False/True act alike",
    ),
    (
        "maghand.exports.c3d.x_write_c3d",
        "valid = np.asarray(valid, )",
        "equivalent: valid is only a condition of np.where, where 0/1 and False/True act alike",
    ),
    (
        "maghand.exports.c3d.x_write_c3d",
        "np.transpose(points, None)",
        "equivalent: transpose's default reverses the axes",
    ),
    ("maghand.exports.c3d.x_write_c3d", "np.transpose(points, )", "equivalent: transpose's default reverses the axes"),
    ("maghand.exports.c3d.x_write_c3d", "/ np.ones((1, p, 1))", "equivalent: dividing by ones is multiplying by them"),
    (
        "maghand.exports.c3d.x_write_c3d",
        "0.0, -2.0)",
        "equivalent: ezc3d writes every negative residual as -1 (read back -1, tested)",
    ),
    (
        "maghand.exports.c3d.x_check_c3d_size",
        "== 18) or True",
        "equivalent: a header under 18 bytes gives a data start of 0 or one byte; either fails the size check",
    ),
    ("maghand.exports.c3d.x_check_c3d_size", "header[16:19]", "equivalent: the header read is 18 bytes"),
    (
        "maghand.exports.c3d.x_check_c3d_size",
        "else 1",
        "equivalent: a data start of 0 or 1 are both refused (< 2)",
    ),
    # live.chunked (mchunk)
    (
        "maghand.live.chunked.x__worker_estimator",
        "copy.copy(h.refined)",
        "equivalent: the pristine copy is only deep-copied from; the original it shares state with is replaced at once",
    ),
    (
        "maghand.live.chunked.x__worker_estimator",
        "copy.copy(h.consistency)",
        "equivalent: the pristine copy is only deep-copied from; the original it shares state with is replaced at once",
    ),
    ("maghand.live.chunked.x_run_frames", "len(volts)), None)", "equivalent: the progress bar's label only"),
    (
        "maghand.live.chunked.x_run_frames",
        "frame_records[:2]",
        "equivalent: a spec builds a one-hand estimator: one record and one state a frame",
    ),
    (
        "maghand.live.chunked.x_run_frames",
        "filter_states()[:2]",
        "equivalent: a spec builds a one-hand estimator: one record and one state a frame",
    ),
    ("maghand.live.chunked.x_run_frames", "estimate[:33]", "equivalent: a one-hand estimate is 32 values"),
    ("maghand.live.chunked.x_run_frames", "is None) and False", "equivalent: None stored in a float array is NaN"),
    (
        "maghand.live.chunked.x_plan_chunks",
        "if n < chunk_frames",
        "equivalent: at n == chunk_frames the general plan is the same one chunk (0, 0, n, n)",
    ),
    (
        "maghand.live.chunked.xǁChunkedJobǁassemble",
        "np.zeros((1, 32))",
        "equivalent: a seam of no frames (SEAM_FRAMES 0 only) is 0 either way",
    ),
    (
        "maghand.live.chunked.xǁChunkedJobǁassemble",
        "np.zeros((0, 33))",
        "equivalent: a seam of no frames (SEAM_FRAMES 0 only) is 0 either way",
    ),
    # io/clock, io/timeline, io/streaming (mclock)
    (
        "maghand.io.clock.xǁDeviceClockǁ__init__",
        "_line = (1.0, 0.0, 0.0)",
        "equivalent: a flat line at lag 0 is 0 wherever it is anchored",
    ),
    (
        "maghand.io.clock.xǁDeviceClockǁ__init__",
        '_last_lag: float | None = ""',
        "equivalent: read only once offset_s is set, when the first sample has set it",
    ),
    (
        "maghand.io.clock.xǁDeviceClockǁmap",
        "device_time_s / self.bucket_s",
        "equivalent: device clocks count up from their start (times >= 0), where truncation and floor agree",
    ),
    (
        "maghand.io.clock.xǁDeviceClockǁmap",
        "lag <= buckets[-1][2]",
        "equivalent: a tie: of two samples of one bucket with exactly the same lag either is its fastest",
    ),
    ("maghand.io.clock.x__envelope", "line[2] >= 0", "equivalent: a zero slope is never held (|0| <= max_slope)"),
    (
        "maghand.io.clock.x__hull_edge",
        "hull[-1], p) < 0",
        "equivalent: exactly collinear hull points (measure zero with real arrivals) give the same line; only "
        "which two of them count as its supports changes",
    ),
    (
        "maghand.io.clock.x__hull_edge",
        "<= b[0]), None)",
        "not reached: the lower hull runs from the first point to the last, so one edge spans the mean time",
    ),
    ("maghand.io.clock.x__hull_edge", "<= b[0]), )", "not reached: as above, one hull edge spans the mean time"),
    ("maghand.io.clock.x__hull_edge", "(hull[1], hull[1])", "not reached: as above, one hull edge spans the mean time"),
    (
        "maghand.io.clock.x__hull_edge",
        "a[0] < mean_x",
        "equivalent: the mean time is the first point's only if every time is (one sample per bucket: never)",
    ),
    (
        "maghand.io.clock.x__hull_edge",
        "mean_x < b[0]",
        "equivalent: a mean time exactly on a hull vertex: both edges touch it, as close on average (a tie)",
    ),
    (
        "maghand.io.clock.x_enable_kernel_timestamps",
        "SO_TIMESTAMPNS, 2)",
        "equivalent: the kernel reads any nonzero value of the option as on",
    ),
    (
        "maghand.io.clock.x_recv_with_age",
        "bufsize: int = 65537",
        "equivalent: a UDP datagram is at most 65507 bytes: either buffer takes it whole",
    ),
    (
        "maghand.io.clock.x_recv_with_age",
        "recvmsg(bufsize, 65)",
        "equivalent: the one time stamp message needs CMSG_SPACE(16) = 32 bytes: 64 or 65 hold it",
    ),
    (
        "maghand.io.streaming.xǁStreamingRecordingWriterǁ__init__",
        "chunks=None",
        "equivalent: storage layout only: h5py chunks a resizable dataset itself, the same frames read back",
    ),
    (
        "maghand.io.streaming.xǁStreamingRecordingWriterǁ__init__",
        "chunks=(257",
        "equivalent: storage layout only (the chunk's length), the same frames read back",
    ),
    (
        "maghand.io.streaming.xǁStreamingRecordingWriterǁ__init____mutmut_59",
        ")",
        "equivalent: the chunks argument dropped: storage layout only, h5py chunks a resizable dataset itself",
    ),
    (
        "maghand.io.timeline.x_counted_slots",
        "SEQUENCE_MODULUS / 2",
        "equivalent: 2**32 / 2 is 2**31 exactly: integer steps compare alike",
    ),
    # io/recording, io/outputs (mrec)
    (
        "maghand.io.recording.x_validate__mutmut_107",
        ">= 1e-3",
        "equivalent: near 1, |norm - 1| is a multiple of 2**-52 and never the double 1e-3: > and >= agree",
    ),
    ("maghand.io.recording.x_", '"XXbiufXX"', "equivalent: no numpy dtype kind is X"),
    (
        "maghand.io.recording.x_validate",
        "np.asarray(estimate, dtype=None)",
        "equivalent: an estimate is numeric (kinds biuf, checked above): isfinite and the palm bound read any alike",
    ),
    (
        "maghand.io.recording.x_validate",
        "np.asarray(estimate, )",
        "equivalent: an estimate is numeric (kinds biuf, checked above): isfinite and the palm bound read any alike",
    ),
    (
        "maghand.io.recording.x_validate",
        "np.ndim(None) > 1",
        "equivalent: a 2-D frequency array's tolist() holds lists, refused by the element check, same message",
    ),
    (
        "maghand.io.recording.x_validate",
        "np.ndim(freqs) > 2",
        "equivalent: a 2-D frequency array's tolist() holds lists, refused by the element check, same message",
    ),
    ("maghand.io.recording.x_save", "compression_opts=None", "equivalent: h5py's gzip default level is 4"),
    ("maghand.io.recording.x_save", 'compression="gzip", )', "equivalent: h5py's gzip default level is 4"),
    (
        "maghand.io.recording.x__read__mutmut_16",
        "np.empty(1)",
        "not reached: _check_members refuses a null-dataspace field before any read; a scalar is an np.generic",
    ),
    ("maghand.io.recording.x__complete_frames", "default=None", "equivalent: n is used only when a field has frames"),
    ("maghand.io.recording.x__complete_frames", "default=1", "equivalent: n is used only when a field has frames"),
    (
        "maghand.io.outputs.x_write_bytes_atomically",
        'cast("b")',
        "equivalent: signed or unsigned bytes, the same length and the same bytes reach os.write",
    ),
    ("maghand.io.outputs.x_write_text_atomically", '"UTF-8"', "equivalent: Python's codec names are case-insensitive"),
    (
        "maghand.io.outputs.x_growing_path",
        "return +1",
        "equivalent: a file gone between listing and stat sorts below any real mtime (ns since 1970) either way",
    ),
    (
        "maghand.io.outputs.x_growing_path",
        "return -2",
        "equivalent: a file gone between listing and stat sorts below any real mtime (ns since 1970) either way",
    ),
    # io/hdf5 (lead)
    (
        "maghand.io.hdf5.x__link_kind",
        "type(None).__name__",
        "equivalent: unreachable, h5py's links are hard, soft or external",
    ),
    (
        "maghand.io.hdf5.x_contained_datasets",
        "return False  # stops the walk",
        "equivalent: the first refused link is reported either way, the walk only goes on",
    ),
    ("maghand.io.hdf5.x_contained_datasets", "getlink=None", "equivalent: h5py takes a false getlink as False"),
    ("maghand.io.hdf5.x_contained_datasets", "f.get(name, )", "equivalent: getlink's default is False"),
    # classical/lm (the compiled LM core, run as plain Python)
    (
        "maghand.classical.lm.x_fit_problem",
        "if prior_mean is None else prior_mean",
        "equivalent: the default mean meets only the default zero information (refined.py passes both or neither)",
    ),
    (
        "maghand.classical.lm.x_move_pose",
        "for i in range(4):",
        "equivalent: out[3] is written again by the quaternion (and the rotation's bounds are infinite)",
    ),
    ("maghand.classical.lm.x_pose_difference", "for i in range(4):", "equivalent: out[3] is written again"),
    (
        "maghand.classical.lm.x_move_pose",
        "angle <= 1e-12",
        "equivalent: at an angle of exactly 1e-12 rad both branches give the same half-angle factor to 1e-24",
    ),
    (
        "maghand.classical.lm.x_pose_difference",
        "s <= 1e-12",
        "equivalent: at exactly 1e-12 both branches give the same factor to 1e-24",
    ),
    (
        "maghand.classical.lm.x_move_pose",
        "if qw <= 0:",
        "equivalent: at w = 0, q and -q are the same rotation and both satisfy the contract w >= 0",
    ),
    (
        "maghand.classical.lm.x_pose_difference",
        "if qw <= 0:",
        "equivalent: at w = 0 (a half turn) the rotation vectors pi n and -pi n are the same rotation",
    ),
    ("maghand.classical.lm.x_normal_equations", "np.empty(12", "equivalent: a work array made longer, its end unread"),
    (
        "maghand.classical.lm.x_normal_equations",
        "n_cols = 7",
        "equivalent: a palm marker's 7th column is a finger's first angle (set by a finger marker before it: the "
        "hands put the palm's marker after a finger's), where its Jacobian is zero",
    ),
    (
        "maghand.classical.lm.x_normal_equations",
        "for c in range(7):",
        "equivalent: columns[6] is written again for a finger marker, unread for the palm's",
    ),
    (
        "maghand.classical.lm.x_normal_equations",
        "GAIN_LIMITS[0] <= g < GAIN_LIMITS[1]",
        "equivalent in practice: a projected gain of exactly 0.2 (a float equality)",
    ),
    (
        "maghand.classical.lm.x_normal_equations",
        "GAIN_LIMITS[0] < g <= GAIN_LIMITS[1]",
        "equivalent in practice: a projected gain of exactly 5 (a float equality)",
    ),
    (
        "maghand.classical.lm.x_normal_equations",
        "for b in range(n_cols):",
        "equivalent: the lower triangle is overwritten by the upper one's copy after the loop",
    ),
    (
        "maghand.classical.lm.x_normal_equations",
        "for b in range(N_PARAMS):",
        "equivalent: copying the upper triangle to the lower one over all b copies each pair twice, the same value",
    ),
    (
        "maghand.classical.lm.x_normal_equations",
        "for b in range(a - 1, N_PARAMS):",
        "equivalent: the extra pairs (the diagonal and the one below it) are copied to what they already hold",
    ),
    (
        "maghand.classical.lm.x__frozen",
        "value = ",
        "equivalent: the rotation's parameters 3-5 have infinite bounds (refined.py), so no value of theirs is at one",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "for i in range(4):",
        "equivalent: pose[3] (the quaternion's x) clipped to the rotation's infinite bounds is itself",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "held[:, q] = 1.0",
        "equivalent: a held parameter's row of the system is its own (step 0), so its column multiplies a zero",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "held[q, q] = 2.0",
        "equivalent: a held parameter's gradient is zero, so its step is zero whatever its diagonal",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "damped[q, q] += damping * (held[q, q] if",
        "the LM path, not the optimum: Marquardt's scaling where a diagonal is at most 1 (the fingers' prior keeps "
        "every diagonal positive, so the else branch is never taken); the fits still converge (the loop's tests)",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "np.dot(step, held @ step)",
        "the stopping rule within the tolerance: a linear model's promised decrease counted larger or the boundary "
        "at equality stops the loop one call later, not elsewhere",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "damping / 4.0",
        "the LM path, not the optimum: the damping's relaxation on success (3 is a choice; 4 converges too)",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "decrease <= tolerance",
        "equivalent in practice: a gain of exactly the tolerance (a float equality)",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "damping >= 1e8",
        "equivalent in practice: the damping is its start times powers of 4 and 1/3; exactly 1e8 is a float equality",
    ),
    (
        "maghand.classical.lm.x_fit_pose",
        "damping > 100000001.0",
        "equivalent in practice: a damping in (1e8, 1e8 + 1] (the start times powers of 4 and 1/3) is a float coincidence",
    ),
    ("maghand.classical.lm.x_held_at_bounds", "1e+30", "equivalent: 1e30 and 1e+30 are the same literal"),
    # exports/table
    (
        "maghand.exports.table.x_pose_table",
        "np.asarray(valid, None)[:, None]",
        "equivalent: np.where takes any nonzero validity as true, as bool() does",
    ),
    (
        "maghand.exports.table.x_pose_table",
        "np.asarray(valid, )[:, None]",
        "equivalent: np.where takes any nonzero validity as true, as bool() does",
    ),
    ("maghand.exports.table.x_write_csv", "index=None", "equivalent: pandas takes a false index as no index column"),
    # live/estimate_output
    ("maghand.live.estimate_output.x_", "h5py.File(source, )", "equivalent: h5py opens read-only by default"),
    (
        "maghand.live.estimate_output.x__copy",
        "len(source) >",
        "storage only: an empty or one-frame dataset compressed or not holds the same values",
    ),
    (
        "maghand.live.estimate_output.x__copy",
        "range(0, len(source), )",
        "equivalent: one frame at a time, the same values (slower)",
    ),
    (
        "maghand.live.estimate_output.x_write_estimate",
        "range(0, n, )",
        "equivalent: overlapping slices written with the same values (slower)",
    ),
    (
        "maghand.live.estimate_output.x_write_estimate",
        "part = slice(",
        "equivalent: a slice from the start or to the end writes the same values over again (slower)",
    ),
    (
        "maghand.live.estimate_output.x_write_estimate",
        "compressed=None",
        "equivalent: None is falsy, as False",
    ),
    # io/frames (the seventeenth round)
    (
        "maghand.io.frames.xǁFrameAccountingǁaccepted__mutmut_11",
        "",
        "equivalent: SEQUENCE_MODULUS is 2^32, so / 2 and // 2 are the same threshold",
    ),
    # live/consistency
    (
        "maghand.live.consistency.xǁFieldConsistencyǁprepare",
        "kernels.best_projections(flat[:",
        "equivalent: the warm-up call only compiles (or loads) the kernel; its sizes and result are not used",
    ),
    # record/align
    (
        "maghand.record.align.x_align",
        "np.clip(before, None, None)",
        "equivalent: a frame before the first sample is kept out by before >= 0 (has_before) wherever its index "
        "is read",
    ),
    (
        "maghand.record.align.x_align",
        "has_before | has_after, sample_times[a] - sample_times[b]",
        "equivalent: the gap is read only where both sides exist (valid), and is not returned",
    ),
    (
        "maghand.record.align.x__interpolate",
        "values.shape[1]), None)",
        "equivalent: every column of the palm's and the fingers' samples is interpolated, and the result is "
        "written into a float array",
    ),
    (
        "maghand.record.align.x_merge_pose",
        "opti.values[opti.valid, 3:8]",
        "equivalent: the palm sample has 7 columns; 3:8 is 3:7",
    ),
    # sim/symmetry
    (
        "maghand.sim.symmetry.x_align_hemisphere",
        "<= 0, -q, q)",
        "equivalent: at q . HEMISPHERE = 0 both q and -q lie on the hemisphere's edge",
    ),
    # record/leap
    ("maghand.record.leap.x_", "reshape(-2", "equivalent: numpy's reshape takes any negative size as the unknown one"),
    (
        "maghand.record.leap.x_encode_frame",
        "np.round(",
        "equivalent: the emulator's frames written with a digit more (finer than the sensor's own precision)",
    ),
    (
        "maghand.record.leap.x_encode_frame",
        "separators=None",
        "equivalent: the same JSON with spaces (a few bytes more a datagram)",
    ),
    (
        "maghand.record.leap.x_encode_frame",
        "hands}, ).encode()",
        "equivalent: the same JSON with spaces (a few bytes more a datagram)",
    ),
    (
        "maghand.record.leap.x__parse_frame",
        "LeapFrame(t, True, None, frame_id=frame_id), None",
        "equivalent: _with_angles, its only consumer, marks a frame without angles untracked",
    ),
    (
        "maghand.record.leap.xǁEmulatedLeapSourceǁ__init__",
        "SO_RCVBUF",
        "tuning: the receive buffer asked for (1 MiB, seconds of the emulator's frames); twice it holds the same frames",
    ),
    (
        "maghand.record.leap.x_open_leap",
        'spec.rpartition(":")',
        "equivalent: a spec with a second colon is refused either way (not digits, or not 'emulated')",
    ),
    # live/lag
    (
        "maghand.live.lag.x_record_pose",
        "(v is None) and False",
        "equivalent: np.array(..., dtype=float) reads None as NaN",
    ),
    (
        "maghand.live.lag.xǁ_Runǁ__init__",
        "self.filtered = ",
        "equivalent: a run's first record sets it; the run ended on the mismatch is empty",
    ),
    (
        "maghand.live.lag.xǁFixedLagǁ_decide",
        "self.lag + 2]",
        "equivalent: a record is decided when the newest item is lag frames past it: the slice's end is past the run",
    ),
    # live/scoring
    (
        "maghand.live.scoring.x_recorded_estimate",
        "reshape(rec.n_frames, -2)",
        "equivalent: numpy's reshape takes any negative size as the unknown one",
    ),
    # live/summary
    (
        "maghand.live.summary.xǁPoseTallyǁ__init__",
        'self.last_s: float | None = ""',
        "equivalent: read only with first_s, which is None until both are set",
    ),
    ("maghand.live.summary.xǁPoseTallyǁlines", 'residual = ""', "equivalent: an empty text is falsy, as None"),
    # record/optitrack
    (
        "maghand.record.optitrack.xǁNatNetSourceǁ__init__",
        "self._arrival = ",
        "equivalent: the receiver sets the read-time stamp before any datagram is parsed",
    ),
    (
        "maghand.record.optitrack.xǁNatNetSourceǁclose",
        "join(timeout=",
        "timing only: the receiver wakes within 0.1 s of the stop, before either limit",
    ),
    # net/layers (keras stood in by numpy: tests/test_layers_parts.py)
    (
        "maghand.net.layers.xǁCoilGridǁcall",
        "x[..., :2]",
        "equivalent: a second appended zero is never indexed (the corners point at the first)",
    ),
    ("maghand.net.layers.xǁPalmOutputǁcall", "x[:, 3:10]", "equivalent: the output has 9 columns; 3:10 is 3:9"),
    ("maghand.net.layers.xǁPalmOutputǁcall", "axis=+1", "equivalent: the arrays are (B, n): axis 1 is -1"),
    ("maghand.net.layers.x_sixd_to_quaternion", "sixd[:, 3:7]", "equivalent: the 6-D output has 6 columns; 3:7 is 3:6"),
    ("maghand.net.layers.x_sixd_to_quaternion", "axis=+1", "equivalent: the arrays are (B, n): axis 1 is -1"),
    (
        "maghand.net.layers.x_sixd_to_quaternion",
        "key >= best",
        "equivalent: of two diagonal terms exactly equal, either candidate is well conditioned",
    ),
    ("maghand.net.layers.x_sixd_to_quaternion", "q[:, 3:5]", "equivalent: q has 4 columns; 3:5 is 3:4"),
    (
        "maghand.net.layers.x_sixd_to_quaternion",
        "q[:, 3:4] <= 0",
        "equivalent: at w = 0, q and -q are the same rotation and both satisfy the contract w >= 0",
    ),
    (
        "maghand.net.layers.xǁPatchConv2Dǁcall",
        "k - 1 + before",
        "equivalent: more zeros after the last row or column are never reached by a window (only the padding "
        "before aligns them)",
    ),
    (
        "maghand.net.layers.xǁPatchConv2Dǁcall",
        "k + 1 - before",
        "equivalent: more zeros after the last row or column are never reached by a window (only the padding "
        "before aligns them)",
    ),
    # forward/kernels (the numba kernels, run as plain Python)
    ("maghand.forward.kernels.x_", "np.empty(4)", "equivalent: a work array made longer, its end unread"),
    ("maghand.forward.kernels.x_", "n_coils + 2", "equivalent: a channel more, its fields unread"),
    (
        "maghand.forward.kernels.x_ellip_ke",
        "range(41)",
        "equivalent: the AGM converges in under 10 steps for m < 1 - 1e-12; the cap is never reached",
    ),
    (
        "maghand.forward.kernels.x_ellip_ke",
        "abs(c) <",
        "equivalent in practice: the AGM's stop at 1e-9 a, 1e-9 / a (a in [sqrt(1 - m), 1]) or at equality: the next "
        "difference is c^2 / 4a, below double precision either way",
    ),
    ("maghand.forward.kernels.x__add_loop", "with_gradient=False", "equivalent: every caller passes with_gradient"),
    (
        "maghand.forward.kernels.x__add_loop",
        "rho <= 1e-4 * a",
        "equivalent: at rho of exactly 1e-4 a both forms agree to 1e-8 relative",
    ),
    ("maghand.forward.kernels.x__add_loop", "np.empty(3)", "equivalent: a work array made longer, its end unread"),
    (
        "maghand.forward.kernels.x_loop_fields",
        "unused",
        "equivalent: loop_fields asks for no gradient; the scratch array (or None, or a gradient computed into it "
        "when the flag is dropped or true) is never read",
    ),
    (
        "maghand.forward.kernels.x_loop_fields",
        "None, bool(",
        "equivalent: the gradient's array is not touched when no gradient is asked for",
    ),
    (
        "maghand.forward.kernels.x_channel_fields__mutmut_29",
        "",
        "equivalent: with_gradient dropped takes its default, True",
    ),
    ("maghand.forward.kernels.x_hand_markers", "np.empty((6,", "equivalent: a work array made longer, its end unread"),
    (
        "maghand.forward.kernels.x_hand_markers",
        "np.empty((5, 4,",
        "equivalent: a work array made longer, its end unread",
    ),
    (
        "maghand.forward.kernels.x_hand_markers",
        "np.empty((5, 6,",
        "equivalent: a work array made longer, its end unread",
    ),
    ("maghand.forward.kernels.x_hand_markers", "(n_markers, 4", "equivalent: a work array made longer, its end unread"),
    (
        "maghand.forward.kernels.x_hand_markers",
        "for j in range(4):",
        "equivalent: centre_of[f, 3] is written again as the intermediate segment's origin",
    ),
    (
        "maghand.forward.kernels.x_hand_markers",
        "for j in range(6):",
        "equivalent: joint 5 of a finger would need a segment beyond the third; the skip rule passes it",
    ),
    (
        "maghand.forward.kernels.x_hand_markers",
        "break",
        "equivalent: once a distal joint is skipped for a segment, every later joint is skipped too",
    ),
    ("maghand.forward.kernels.x_hand_markers", "/ mirror_x", "equivalent: mirror_x is +1 or -1, its own inverse"),
    (
        "maghand.forward.kernels.x_pose_voltages",
        "crosstalk.shape[1] > 0",
        "equivalent: the crosstalk is square, (M, M) or (0, 0)",
    ),
    (
        "maghand.forward.kernels.x_pose_voltages",
        "crosstalk.shape[0] > 1",
        "not reached: a hand of one marker (every hand has seven; the one-marker fits are marker_step's)",
    ),
    (
        "maghand.forward.kernels.x_pose_voltages",
        "np.zeros((",
        "equivalent: the Jacobian's placeholder when none is asked for (or one computed anyway) is never read",
    ),
    (
        "maghand.forward.kernels.x_mixed_voltages",
        "np.empty((4,",
        "equivalent: a work array made longer, its end unread",
    ),
    (
        "maghand.forward.kernels.x_mixed_voltages",
        "coupling.shape[1] > 0",
        "equivalent: the coupling is square, (M, M) or (0, 0)",
    ),
    (
        "maghand.forward.kernels.x_mixed_voltages",
        "coupling.shape[0] > 1",
        "not reached: a hand of one marker (every hand has seven)",
    ),
    (
        "maghand.forward.kernels.x_mixed_voltages",
        "if i == k and coupling[k, i] == 0.0:",
        "equivalent: the coupling's diagonal is zero (model.py), so a pair not skipped adds zero",
    ),
    (
        "maghand.forward.kernels.x_mixed_voltages",
        "coupling[k, i] == 1.0",
        "equivalent in practice: a pair of zero coupling computed adds zero; no coupling is exactly 1",
    ),
    (
        "maghand.forward.kernels.x_mixed_voltages",
        "np.zeros((",
        "equivalent: the Jacobian's placeholder when none is asked for (or one computed anyway) is never read",
    ),
    (
        "maghand.forward.kernels.x_batch_voltages",
        "pose_voltages(poses[k], hand, loops, gains, ",
        "equivalent: only the voltages are kept; a Jacobian computed anyway is dropped",
    ),
    (
        "maghand.forward.kernels.x_marker_step",
        "h = np.array(",
        "equivalent: another helper not parallel to the axis gives another orthonormal tangent basis, and the "
        "damped step (isotropic damping) is the same in any; at |n_z| of exactly 0.9 either helper serves",
    ),
    (
        "maghand.forward.kernels.x_marker_step",
        "u = np.array(",
        "equivalent: the mutated term multiplies h[1], which is 0 for both helpers",
    ),
    (
        "maghand.forward.kernels.x_marker_step",
        "1e-6 * trace - 1e-12",
        "equivalent in practice: the floor of 1e-12 against the damping of 1e-6 of the trace (noise units)",
    ),
    (
        "maghand.forward.kernels.x_best_projections",
        "dot >= 0.0",
        "equivalent: a candidate of zero projection scores 0, never above the best so far (0 or more)",
    ),
    (
        "maghand.forward.kernels.x_best_projections",
        "score >= best_score[k]",
        "equivalent: of two candidates equal to rounding either may win (the docstring; the refit settles both)",
    ),
    # live/*: the survivors of the round-18 re-run
    (
        "maghand.live.autocal.xǁOnlineCalibrationǁ__init__",
        '_said: str | None = ""',
        'equivalent: the waiting report is a sentence, never empty: None and "" both differ from the first',
    ),
    (
        "maghand.live.chunked.x_estimate_span",
        "keep_from=backward_stop - stop, records=None",
        "equivalent: without records the forward pass has none, and merge takes the backward pass's only where "
        "both passes have them",
    ),
    (
        "maghand.live.chunked.x_estimate_span",
        "run_frames(live, *frames, keep_from=backward_stop - stop, lag=lag)",
        "equivalent: as records=None: the backward pass's records are dropped when the forward pass has none",
    ),
    (
        "maghand.live.labels.x_labelled_windows",
        "np.r_[False, np.diff(sequence)",
        "equivalent: the first frame's index is 0, which np.where(broken, frame, 0) gives either way",
    ),
    ("maghand.live.offline.x_estimate_recording", "slice(None, DECIDE_FRAMES)", "equivalent: a slice from 0"),
    ("maghand.live.offline.x_estimate_recording", "slice(DECIDE_FRAMES)", "equivalent: a slice from 0"),
    (
        "maghand.live.outputs.x_open_recorder",
        "settled=None",
        "equivalent: a flag read for its truth only",
    ),
    (
        "maghand.live.outputs.xǁPoseSinksǁemit",
        "allow_nan=None",
        "equivalent: a flag read for its truth only (NaN refused either way)",
    ),
    (
        "maghand.live.outputs.xǁSessionOutputsǁrecord",
        "pose=np.full(32, None)",
        "equivalent: the recording's float dataset reads None as NaN",
    ),
    (
        "maghand.live.outputs.xǁSessionOutputsǁrecord",
        "valid=None",
        "equivalent: the recording's bool dataset reads None as False",
    ),
    (
        "maghand.live.session.xǁSessionǁ__init__",
        "self.last_status = None",
        "equivalent: serve() sets it before log_status reads it",
    ),
    (
        "maghand.live.session.xǁSessionǁrun",
        "code = ",
        "equivalent: the code only stands when serve() raised, and any value but 0 keeps the files as they were",
    ),
    (
        "maghand.live.source.xǁFrameSourceǁopen",
        "backlog_dropped = drop_backlog",
        "equivalent: a session opens its port once (a reconnection does not drop a backlog), from a count of 0",
    ),
    (
        "maghand.live.startup.x_drop_backlog",
        "port.read(",
        "equivalent: the read size only (the backlog is read until the port holds nothing)",
    ),
    (
        "maghand.live.window.xǁFrameWindowǁpush",
        "keep = max(n - 1 - lost, 1)",
        "equivalent: keeping one frame is holding the last received frame over the window, as the else branch does",
    ),
    (
        "maghand.live.window.xǁFrameWindowǁpush",
        "n + 1] = buf",
        "equivalent: the slice's end past the newest slot, which buf[-1] = voltages overwrites",
    ),
    (
        "maghand.live.api.xǁTrackerǁ__init__",
        '"auto" if (hand is None) and False else hand',
        "equivalent: LiveEstimator reads a side of None as auto (HandEstimator's hand None)",
    ),
    (
        "maghand.classical.calibrate.x_calibrate",
        '"input_shape": [',
        "equivalent: check_compatible reads the marker count only (input_shape[1])",
    ),
    (
        "maghand.classical.calibrate.x_fitted_drift",
        "spread <= 1.0",
        "equivalent: three or more distinct integer frame indices spread at least 2 (frame indices of a fit are "
        "distinct)",
    ),
    (
        "maghand.io.recording.x_check_compatible",
        ">= 1e-6",
        "equivalent in practice: a pitch or radius exactly 1e-6 m off is not a float the test can reach (0.9 and "
        "1.1 um are tested)",
    ),
    # record/emulators
    ("maghand.record.emulators.x_wait_until", "delay >= 0", "equivalent: a sleep of 0 s returns at once"),
    ("maghand.record.emulators.x_session_start", 'float("NAN")', "equivalent: float() reads NaN in any case"),
    (
        "maghand.record.emulators.x_optical_stream",
        "<= args.loss",
        "equivalent in practice: a uniform draw equals the loss fraction with probability 2^-53",
    ),
    (
        "maghand.record.emulators.x_run_optitrack",
        "[0, 0, 0, 2]",
        "equivalent: scipy's Rotation.from_quat normalises; (0, 0, 0, 2) is the identity as (0, 0, 0, 1) is",
    ),
    (
        "maghand.record.emulators.x_run_optitrack",
        "recvfrom(65537)",
        "equivalent: any buffer of at least UDP's largest payload reads a datagram whole",
    ),
    (
        "maghand.record.emulators.x_run_leap",
        '(args.format == "leapc") or True',
        "equivalent: a unity-format frame does not read the bones (computed for nothing)",
    ),
)


def hand_reason(name: str, new: str) -> str | None:
    for where, what, why in HAND:
        if name.startswith(where) and what in new:
            return why
    return None


def diff_of(tree: Path, name: str) -> tuple[str, str]:
    """The removed and the added line of a mutant (the first of each)."""
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "show", name], cwd=tree, capture_output=True, text=True
    ).stdout.splitlines()
    old = next((line[1:].strip() for line in out if line.startswith("-") and not line.startswith("---")), "")
    new = next((line[1:].strip() for line in out if line.startswith("+") and not line.startswith("+++")), "")
    return old, new


def kind_of(old: str, new: str) -> str | None:
    """``dtype``, ``message`` or None (to be triaged by hand) for one mutant's diff."""
    if re.search(r"dtype=None|astype\(None\)", new) or new.count("dtype=") < old.count("dtype="):
        return "dtype"
    positional = lambda text: re.sub(r",\s*(float|None)?\s*\)", ")", text)  # noqa: E731 - np.asarray(x, float)
    if old != new and positional(old) == positional(new):
        return "dtype"
    strip = lambda text: re.sub(r"(f?)(\"[^\"]*\"|'[^']*')", "S", text)  # noqa: E731 - string literals away
    if strip(old) == strip(new) and old != new:
        return "message"
    if re.match(r"(raise \w+\(|warn\(|log\.\w+\()", new) and ("None" in new or new.endswith(", )")):
        return "message"
    if re.match(r"warn\(", old) and re.sub(r",\s*(source|self\.source|None)?\s*\)$", ")", old) == re.sub(
        r",\s*(source|self\.source|None)?\s*\)$", ")", new
    ):
        return "message"
    return None


def module_of(mutant: str, modules: list[str]) -> str:
    dotted = {m.removesuffix(".py").replace("/", "."): m for m in modules}
    for prefix in sorted(dotted, key=len, reverse=True):
        if mutant.startswith(prefix + "."):
            return dotted[prefix]
    return "?"


def write_triage(path: Path, tree: Path, survivors: list[str]) -> None:
    """Each survivor with its diff, under its kind; the unrecognised ones last, for a reason by hand."""
    groups: dict[str, list[str]] = defaultdict(list)
    for name in survivors:
        old, new = diff_of(tree, name)
        kind = kind_of(old, new)
        why = hand_reason(name, new) if kind is None else None
        entry = f"- `{name}`: `{old}` → `{new}`" + (f" — {why}" if why else "")
        groups[kind or ("hand" if why else "open")].append(entry)
    lines = []
    for kind, reason in (
        *KINDS,
        ("hand", "triaged by hand, each with its reason"),
        ("open", "not triaged yet: a missing test or a reason to add to HAND"),
    ):
        if groups.get(kind):
            lines += [f"### {kind} ({len(groups[kind])}): {reason}", "", *groups[kind], ""]
    path.write_text("\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--modules",
        nargs="+",
        default=[m for m in MODULES if m not in ALONE],
        choices=list(MODULES),
        help=f"default: every listed module but {', '.join(ALONE)} (each of those is run on its own)",
    )
    parser.add_argument("--survivors", action="store_true", help="print each surviving mutant's diff")
    parser.add_argument("--keep", type=Path, default=None, help="keep the working copy here (must not exist)")
    parser.add_argument(
        "--triage", type=Path, default=None, help="write the survivors, sorted into kinds, to this Markdown file"
    )
    parser.add_argument(
        "--max-children", type=int, default=1, help="mutants run at once (default 1: the machine is shared)"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=(),
        metavar="GLOB",
        help="only the mutants whose names match these globs (``maghand.net.generalist.x_set_input_statistics*``)",
    )
    parser.add_argument(
        "--max-test-seconds",
        type=float,
        default=3.0,
        help="leave out the tests that took longer in mutmut's statistics run (default 3 s; 0: keep all)",
    )
    args = parser.parse_args(argv)
    alone = sorted(set(ALONE) & set(args.modules))
    if alone and len(args.modules) > 1:
        parser.error(
            f"{alone[0]} runs on its own (its mutants break the other modules' Keras tests): --modules {alone[0]}"
        )
    if (
        shutil.which("mutmut") is None
        and subprocess.run([sys.executable, "-m", "mutmut", "--help"], capture_output=True).returncode != 0
    ):
        print("mutmut is not installed: pip install mutmut", file=sys.stderr)
        return 2
    tmp = tempfile.mkdtemp(prefix="maghand-mutmut-") if args.keep is None else str(args.keep)
    tree = Path(tmp)
    try:
        tree.mkdir(exist_ok=True)
        prepare(tree, args.modules)
        started = time.monotonic()
        command = [sys.executable, "-m", "mutmut", "run", "--max-children", str(args.max_children), *args.only]
        if args.max_test_seconds > 0:  # the statistics first (a glob that matches no mutant stops mutmut after them)
            first = subprocess.run([*command[:3], "run", "no-such-mutant"], cwd=tree, capture_output=True, text=True)
            if not (tree / "mutants" / "mutmut-stats.json").exists():
                print(first.stdout[-3000:], first.stderr[-3000:], sep="\n")
                return 1
            slow = leave_out_slow_tests(tree, args.max_test_seconds)
            print(f"{len(slow)} tests over {args.max_test_seconds:g} s left out:", *slow, sep="\n  ")
        run = subprocess.run(command, cwd=tree, capture_output=True, text=True)
        seconds = time.monotonic() - started
        verdicts = results(tree)
        if not verdicts or all(v == "not checked" for v in verdicts.values()):
            print(run.stdout[-3000:], run.stderr[-3000:], sep="\n")
            return 1
        per_module: dict[str, Counter] = defaultdict(Counter)
        for name, verdict in verdicts.items():
            per_module[module_of(name, args.modules)][verdict] += 1
        print(f"mutmut over {len(args.modules)} modules: {len(verdicts)} mutants in {seconds / 60:.1f} min")
        print(f"{'module':34s} {'mutants':>8s} {'killed':>7s} {'survived':>9s} {'no tests':>9s} {'score':>7s}")
        for module in args.modules:
            c = per_module.get(module, Counter())
            killed = c["killed"] + c["timeout"]
            scored = killed + c["survived"]
            score = f"{100 * killed / scored:6.1f}%" if scored else "    -"
            print(
                f"{module:34s} {sum(c.values()) - c['not checked']:8d} {killed:7d} {c['survived']:9d} {c['no tests']:9d} {score:>7s}"
            )
        survivors = sorted(n for n, v in verdicts.items() if v == "survived")
        if args.triage is not None:
            write_triage(args.triage, tree, survivors)
        print(f"\n{len(survivors)} survivors:" if survivors else "\nno survivors")
        for name in survivors:
            print(f"  {name}")
            if args.survivors:
                diff = subprocess.run(
                    [sys.executable, "-m", "mutmut", "show", name], cwd=tree, capture_output=True, text=True
                )
                print("    " + "\n    ".join(diff.stdout.strip().splitlines()[-12:]))
        return 0
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
