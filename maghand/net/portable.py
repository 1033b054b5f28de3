"""Adding the LiteRT and ONNX files to a finished run (one trained before every run had them).

    python -m maghand.net.portable models/paper models/general
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from maghand import logs
from maghand.io.outputs import write_text_atomically


def add_portable_exports(model_dir: Path) -> list[Path]:
    """Write the LiteRT and ONNX files of an existing run and list them in its metadata.json.

    The run is first loaded the safe way (every file checked against
    metadata.json), so the new files are converted from verified weights; the
    other hashes are kept as they were.
    """
    from maghand.net.estimator import load
    from maghand.net.export import export_portable

    estimator = load(model_dir)
    paths = export_portable(*estimator.keras_models, model_dir)
    path = model_dir / "metadata.json"
    meta = json.loads(path.read_text())
    meta.setdefault("files_sha256", {}).update({p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths})
    write_text_atomically(path, json.dumps(meta, indent=2))
    return paths


def main(argv=None) -> int:
    """``python -m maghand.net.portable RUN_DIR ...``: add model.tflite and model.onnx to finished runs."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("runs", type=Path, nargs="+")
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    for run in args.runs:
        for written in add_portable_exports(run):
            print(f"wrote {written} ({written.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
