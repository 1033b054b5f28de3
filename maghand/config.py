"""Configuration files (YAML): found, merged with a named base, and validated key by key.

The shipped configurations live in ``maghand/configs/`` (package data, so
they are found when maghand is installed without ``-e``; ``configs/`` at the
repository root points there). A configuration is either complete or names a
``base`` (a shipped name such as ``paper`` or a path) whose values it
overrides section by section. Either way the result is checked against the
shipped configuration of its kind (``paper`` for the paper protocol,
``general`` for the generalist, recognised by its ``stream`` section): an
unknown key, a missing key (other than one the shipped file leaves null) or
a value of the wrong type or out of its range (:data:`RANGES`) is a
:class:`ConfigError` that names the key and the file. Files are read by
:mod:`maghand.io.safe` (size, depth and alias expansion bounded).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TypeVar

from maghand.errors import MaghandError

from maghand.io.safe import UnsafeInputError, quote, read_yaml

SHIPPED_DIR = Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = SHIPPED_DIR / "paper.yaml"

T = TypeVar("T")


class ConfigError(MaghandError, ValueError):
    """A configuration file is missing, malformed or does not match its schema; the message names file and key."""


def resolve(path: str | Path | None) -> Path:
    """The file a configuration argument names: a path, a shipped name (``general``), or a shipped file's
    repository path (``configs/general.yaml``) when maghand runs from an installed package."""
    if path is None:
        return DEFAULT_CONFIG
    path = Path(path)
    if path.exists():
        return path
    for candidate in (SHIPPED_DIR / path.name, SHIPPED_DIR / f"{path}.yaml"):
        if candidate.exists() and (path.parent in (Path("."), Path("configs"))):
            return candidate
    raise ConfigError(f"{path}: no such configuration file")


#: How many configurations a chain of ``base`` names may hold.
MAX_BASES = 8

#: The range of every numeric configuration value, by "section.key" (a list's elements each): (low, high,
#: low_inclusive). A value outside, NaN included, is a ConfigError naming the key. A data table: its lines are alike.
RANGES = {
    "data.train_frames": (1, 10**8, True),
    "data.eval_frames": (1, 10**8, True),
    "data.train_seed": (0, 2**32 - 1, True),
    "data.eval_seed": (0, 2**32 - 1, True),
    "simulator.snr_db": (-20.0, 120.0, True),
    "simulator.noise_v": (0.0, 1.0, False),
    "preprocess.history": (0, 100, True),
    "model.conv_filters": (1, 8192, True),
    "model.kernel_size": (1, 6, True),
    "model.dense_units": (1, 65536, True),
    "model.marker_filters": (1, 8192, True),
    "model.marker_units": (1, 65536, True),
    "model.head_units": (1, 65536, True),
    "model.n_markers": (1, 64, True),
    "training.learning_rate": (0.0, 1.0, False),
    "training.epochs": (1, 100_000, True),
    "training.batch_size": (1, 1 << 20, True),
    "training.test_fraction": (0.0, 0.9, False),
    "training.seed": (0, 2**32 - 1, True),
    "training.warmup_batches": (0, 10**7, True),
    "training.final_learning_rate_fraction": (0.0, 1.0, True),
    "training.recorded_fraction": (0.0, 1.0, True),
    "training.label_max_residual": (0.0, 1e6, False),
    "training.label_residual_quantile": (0.0, 1.0, False),
    "variation.left_fraction": (0.0, 1.0, True),
    "variation.hand_scale": (0.5, 2.0, True),
    "variation.mount_offset_m": (0.0, 0.02, True),
    "variation.mount_tilt_deg": (0.0, 45.0, True),
    "variation.coil_gain": (0.0, 0.5, True),
    "variation.marker_gain": (0.0, 0.5, True),
    "variation.snr_db": (-20.0, 120.0, True),
    "variation.background_sigmas": (0.0, 100.0, True),
    "variation.drift_sigmas": (0.0, 100.0, True),
    "variation.excitation_jitter": (0.0, 0.5, True),
    "variation.crosstalk": (0.0, 0.5, True),
    "variation.rate_hz": (1.0, 10_000.0, True),
    "variation.object_fraction": (0.0, 1.0, True),
    "stream.clips_per_batch": (1, 4096, True),
    "stream.windows_per_clip": (1, 1 << 16, True),
    "stream.batches_per_epoch": (1, 10**7, True),
    "stream.validation_clips": (1, 1 << 16, True),
    "stream.parallel_calls": (1, 256, True),
    "stream.prefetch": (0, 1024, True),
}
#: Keys whose value is a [low, high] interval (low <= high).
INTERVALS = ("variation.hand_scale", "variation.snr_db", "variation.rate_hz")


def _read(path: Path) -> dict:
    try:
        config = read_yaml(path) or {}
    except UnsafeInputError as err:
        raise ConfigError(str(err)) from None
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, got {quote(config)}")
    return config


def load_config(path: str | Path | None = None) -> dict:
    """Read, merge with its ``base`` if it names one, and validate a configuration."""
    path = resolve(path)
    config = _merged(path, ())
    reference = _read(SHIPPED_DIR / f"{run_kind(config, path)}.yaml")
    check_against(config, reference, path)
    check_ranges(config, path)
    return config


#: The kinds of run: ``paper`` trains on recorded sessions (the paper's protocol, maghand.net.training);
#: ``general`` on windows simulated on the fly (maghand.net.generalist). A configuration names its kind.
KINDS = ("paper", "general")


def run_kind(config: dict, source: Path | str = "<config>") -> str:
    """The kind of run a configuration describes (:data:`KINDS`): its ``kind`` key.

    The one place the kind is read. A run's metadata holds the configuration it was trained with; runs
    exported before configurations named their kind carry no ``kind``, and theirs is the sections they
    have: a ``stream`` section only a generalist has.
    """
    if "kind" not in config:
        if "model" in config and "training" in config:  # a run's configuration from before the key existed
            return "general" if "stream" in config else "paper"
        raise ConfigError(f"{source}: missing key 'kind' (one of {', '.join(KINDS)})")
    kind = config["kind"]
    if kind not in KINDS:
        raise ConfigError(f"{source}: 'kind' must be one of {', '.join(KINDS)}, got {quote(kind)}")
    return kind


def _merged(path: Path, chain: tuple) -> dict:
    """The configuration at ``path`` over its chain of bases (``chain``: the files that named this one)."""
    here = path.resolve()
    if here in chain:
        names = " -> ".join(str(p) for p in (*chain, here))
        raise ConfigError(f"{path}: 'base' names a configuration that is already in its chain ({names})")
    if len(chain) >= MAX_BASES:
        raise ConfigError(f"{path}: more than {MAX_BASES} configurations in a chain of bases")
    config = _read(path)
    base_name = config.pop("base", None)
    if base_name is None:
        return config
    if not isinstance(base_name, str):
        raise ConfigError(f"{path}: 'base' must name a configuration, got {quote(base_name)}")
    base = _merged(resolve(base_name) if not Path(base_name).is_absolute() else Path(base_name), (*chain, here))
    for section, values in config.items():
        if isinstance(values, dict) and isinstance(base.get(section), dict):
            base[section] = {**base[section], **values}
        else:
            base[section] = values
    return base


def _in_range(value, low, high, low_inclusive: bool) -> bool:
    above = value >= low if low_inclusive else value > low
    return bool(above and value <= high)  # False for NaN


def check_ranges(config: dict, source: Path | str) -> None:
    """Every numeric value of ``config`` that :data:`RANGES` names within its range (each element of a list),
    and every :data:`INTERVALS` value ordered; else ConfigError naming the key."""
    for key, (low, high, low_inclusive) in RANGES.items():
        section, name = key.split(".")
        value = (config.get(section) or {}).get(name)
        if value is None:
            continue
        values = value if isinstance(value, list) else [value]
        for item in values:
            if item is None:
                continue
            if isinstance(item, bool) or not isinstance(item, (int, float)):  # a key the shipped file leaves null
                raise ConfigError(f"{source}: '{key}' must be a number (or null), got {quote(item)}")
            if not _in_range(item, low, high, low_inclusive):
                bracket = "[" if low_inclusive else "("
                raise ConfigError(f"{source}: '{key}' must lie in {bracket}{low}, {high}], got {quote(item)}")
        if key in INTERVALS and isinstance(value, list) and len(value) == 2 and value[0] > value[1]:
            raise ConfigError(f"{source}: '{key}' is an interval [low, high], got {quote(value)}")


def _type_name(value) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a mapping",
        type(None): "null",
    }.get(type(value), type(value).__name__)


def _matches(value, reference) -> bool:
    if isinstance(reference, bool):
        return isinstance(value, bool)
    if isinstance(reference, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(reference, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(reference, list):
        if not isinstance(value, list):
            return False
        kinds = [r for r in reference if r is not None]
        return (
            all(v is None and None in reference or any(_matches(v, r) for r in kinds) for v in value) if kinds else True
        )
    if reference is None:
        return True
    return isinstance(value, type(reference))


def check_against(config: dict, reference: dict, source: Path | str, prefix: str = "") -> None:
    """Every section and key of ``reference`` present in ``config`` with a value of the same type, and no other
    (mappings are checked the same way one level down; ``prefix`` names where in the file that is)."""
    word = "key" if prefix else "section"
    for name in config:
        if name not in reference:
            raise ConfigError(f"{source}: unknown {word} '{prefix}{name}' (expected one of {', '.join(reference)})")
    for name, ref in reference.items():
        where = f"{prefix}{name}"
        if name not in config:
            if ref is None:  # a key the shipped file leaves null is optional
                continue
            raise ConfigError(f"{source}: missing {word} '{where}'")
        value = config[name]
        if isinstance(ref, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {word} '{where}' must be a mapping, got {quote(value)}")
            check_against(value, ref, source, f"{where}.")
        elif not _matches(value, ref):
            raise ConfigError(f"{source}: '{where}' must be {_type_name(ref)} like {quote(ref)}, got {quote(value)}")


#: Options of every command that configure its logging (maghand.logs.add_arguments), never a setting.
LOGGING_OPTIONS = ("verbose", "quiet")


def settings_from(cls: type[T], options: argparse.Namespace, leave: tuple[str, ...] = ()) -> T:
    """A settings dataclass (``cls``) filled from parsed command-line options of the same names.

    The commands parse with argparse; the library takes typed, frozen dataclasses, so that a caller in Python
    sees every setting, its type and its default, and a mistyped name fails at once instead of deep in a loop.
    Every option must name a field, except the logging options (:data:`LOGGING_OPTIONS`) and those in ``leave``
    (a subcommand's name, an option the command uses itself): an option the dataclass does not know is refused
    with a ``TypeError`` naming it, never silently dropped (a setting that would not reach the code it is for).
    A field missing from ``options`` keeps its default.
    """
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    given = {name: value for name, value in vars(options).items() if name not in (*LOGGING_OPTIONS, *leave)}
    unknown = sorted(set(given) - names)
    if unknown:
        listed = ", ".join("--" + name.replace("_", "-") for name in unknown)
        raise TypeError(f"{cls.__name__} has no setting for the option(s) {listed}: add a field or leave it out")
    return cls(**given)


def help_formatter():
    """The help formatter of every command: descriptions and examples shown as written, and each option's
    default after its help ("(default: 30.0)") unless the help already states it or there is none to state
    (None, a flag's False)."""
    import argparse

    class HelpFormatter(argparse.RawDescriptionHelpFormatter):
        def _get_help_string(self, action):
            text = action.help or ""
            default = action.default
            if (
                "default" in text.lower()
                or default is None
                or default is False
                or default == argparse.SUPPRESS  # --help and --version among them
                or not action.option_strings
            ):
                return text
            shown = " ".join(map(str, default)) if isinstance(default, (list, tuple)) else default
            return f"{text} (default: {str(shown).replace('%', '%%')})"

    return HelpFormatter


def command_parser(doc: str, prog: str | None = None):
    """The argparse parser of a command whose module docstring is its help: the first paragraph is the
    description, the second its examples, the rest notes after them (shown as written); each option's default
    is shown after its help (:func:`help_formatter`)."""
    import argparse

    parts = doc.split("\n\n")
    return argparse.ArgumentParser(
        prog=prog,
        description=parts[0],
        epilog="examples:\n" + "\n\n".join(parts[1:]),
        formatter_class=help_formatter(),
    )
