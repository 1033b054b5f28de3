"""Which runs a models folder holds: finished or not, the committed references, the newest one trained here.

A run is finished when its ``metadata.json`` lists the SHA-256 of its ``weights.h5`` and the file has it:
the two files a committed run keeps in git (.gitignore), so that the answer is the same on a fresh clone,
before the SavedModel, LiteRT and ONNX files are derived (maghand.net.derived), as after. No TensorFlow.
"""

from __future__ import annotations

from pathlib import Path

from maghand.net.estimator import ModelError, read_metadata, verify_files

#: The runs committed with the repository; reproduce/train.py trains beside them, never over them unless told
#: twice (--overwrite --replace-reference).
REFERENCE_RUNS = ("paper", "general")
#: The run reproduce/train.py writes when no --run is given, by protocol: a run of its own, not the reference.
LOCAL_RUNS = {"paper": "paper-local", "general": "general-local"}


def finished(run_dir: Path) -> bool:
    """True if ``run_dir`` holds a finished run (metadata.json and the weights it lists, hashes consistent);
    False if it holds no metadata.json (nothing yet, or a run still training: it resumes). A metadata.json
    whose weights are missing or differ is a ModelError naming the file."""
    from maghand.net.weights import WEIGHTS_FILE

    run_dir = Path(run_dir)
    if not (run_dir / "metadata.json").exists():
        return False
    meta = read_metadata(run_dir)
    listed = meta.get("files_sha256") or {}
    # weights.h5 is what every other file derives from; a run from before it: every file exported with it
    verify_files(run_dir, meta, [WEIGHTS_FILE] if WEIGHTS_FILE in listed else sorted(listed) or [WEIGHTS_FILE])
    return True


def newest(models_dir: Path, fallback: str = "paper") -> str:
    """The name of the finished run trained here last (by metadata.json's modification time), the committed
    references aside; ``fallback`` (the reference) when there is none. Broken runs are passed over."""
    runs = []
    for meta in Path(models_dir).glob("*/metadata.json"):
        if meta.parent.name in REFERENCE_RUNS:
            continue
        try:
            if finished(meta.parent):
                runs.append((meta.stat().st_mtime_ns, meta.parent.name))
        except ModelError:
            continue
    return max(runs)[1] if runs else fallback
