"""Configuration files: validated key by key, found when installed, extended with `base:`."""

import subprocess
from pathlib import Path

import pytest
import yaml

from maghand.config import ConfigError, load_config, resolve
from tests.conftest import reproduce_command

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_configs_load():
    assert load_config()["training"]["epochs"] == 400
    assert load_config("configs/general.yaml")["model"]["architecture"] in ("paper", "scale_free", "per_marker")


@pytest.mark.parametrize(
    "text, words",
    [
        ("base: paper\ntraining:\n  optimzer: adam\n", "unknown key 'training.optimzer'"),
        ("base: paper\ntraining:\n  epochs: many\n", "'training.epochs' must be an integer"),
        ("base: paper\ntraning:\n  epochs: 3\n", "unknown section 'traning'"),
        ("data:\n  dir: x\n", "missing"),
        ("base: paper\nmodel:\n  conv_filters: [1, two]\n", "'model.conv_filters' must be a list"),
    ],
)
def test_a_wrong_config_names_the_key_and_the_file(tmp_path, text, words):
    path = tmp_path / "mine.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="mine.yaml") as err:
        load_config(path)
    assert words in str(err.value)


def test_train_exits_2_on_a_misspelt_key(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("base: paper\ntraining:\n  learning_rte: 0.01\n")
    done = subprocess.run(
        reproduce_command("train.py", tmp_path, "--config", str(path), "--quick"),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert "typo.yaml" in done.stderr and "training.learning_rte" in done.stderr
    assert not (tmp_path / "models").exists()


def test_the_optimizer_setting_chooses_the_optimizer():
    from maghand.net.training import make_optimizer

    assert type(make_optimizer("sgd", 0.1)).__name__ == "SGD"
    assert type(make_optimizer("adam", 0.1)).__name__ == "Adam"
    with pytest.raises(ValueError, match="unknown optimizer 'adagrad'"):
        make_optimizer("adagrad", 0.1)


def test_shipped_configs_are_found_from_any_directory(tmp_path, monkeypatch):
    """Installed without -e there is no configs/ beside the working directory: the packaged files are used."""
    monkeypatch.chdir(tmp_path)
    assert resolve("configs/general.yaml").parent.name == "configs"
    assert resolve("general").name == "general.yaml"
    with pytest.raises(ConfigError, match="no such configuration file"):
        resolve("configs/nothing.yaml")


# -- hostile and out-of-range files (maghand.io.safe, maghand.config.RANGES) ---------------------------------

ALIAS_BOMB = "".join(
    f"{chr(97 + k)}: &{chr(97 + k)} [" + ", ".join([f"*{chr(96 + k)}"] * 9 if k else ["x"] * 9) + "]\n"
    for k in range(9)
)


@pytest.mark.parametrize(
    "text, words",
    [
        (ALIAS_BOMB, "expands to more than"),
        ("base: paper\ntraining: &a {seed: *a}\n", "alias refers to a value that contains it"),
        ("base: paper\ndata: " + "[" * 5000 + "]" * 5000 + "\n", "nested deeper than"),
        ("base: paper\ntraining:\n  seed: 1" + "0" * 400 + "\n", "an integer of 401 digits"),
        ("base: paper\ntraining:\n  epochs: -5\n", "'training.epochs' must lie in [1, 100000], got -5"),
        ("base: paper\ntraining:\n  batch_size: 0\n", "'training.batch_size' must lie in [1"),
        ("base: paper\ntraining:\n  learning_rate: .nan\n", "'training.learning_rate' must lie in (0.0, 1.0], got nan"),
        ("base: paper\ntraining:\n  learning_rate: 0.0\n", "'training.learning_rate' must lie in (0.0"),
        ("base: paper\ntraining:\n  test_fraction: 2.0\n", "'training.test_fraction' must lie in (0.0, 0.9]"),
        ("base: paper\ntraining:\n  test_fraction: 0\n", "'training.test_fraction' must lie in (0.0"),
        ("base: paper\nmodel:\n  conv_filters: [224, 0, 896, 448]\n", "'model.conv_filters' must lie in [1"),
        ("base: general\nvariation:\n  hand_scale: [1.12, 0.88]\n", "'variation.hand_scale' is an interval"),
        ("base: general\nvariation:\n  rate_hz: [30.0, .inf]\n", "'variation.rate_hz' must lie in"),
        ("base: general\nstream:\n  prefetch: -1\n", "'stream.prefetch' must lie in [0"),
        ("base: paper\ndata:\n  train_frames: 'x" + "y" * 5000 + "'\n", "got 'xyyyy"),
    ],
)
def test_a_hostile_or_out_of_range_config_is_refused_with_a_short_message(tmp_path, text, words):
    """Each ends in a ConfigError naming the file (exit 2 from the scripts); a message never quotes more than
    a few characters of a value (the alias bomb's expansion used to be printed whole, after minutes)."""
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert words in str(err.value) and str(path) in str(err.value)
    assert len(str(err.value)) < 400 + len(str(path))


@pytest.mark.parametrize(
    "section, key, value",
    [
        ("training", "test_fraction", 0.9),
        ("training", "learning_rate", 1.0),
        ("training", "epochs", 1),
        ("training", "batch_size", 1),
        ("stream", "prefetch", 0),
        ("variation", "hand_scale", [1.0, 1.0]),
    ],
)
def test_values_at_the_edge_of_their_range_are_accepted(tmp_path, section, key, value):
    base = "general" if section in ("stream", "variation") else "paper"
    path = tmp_path / "c.yaml"
    path.write_text(f"base: {base}\n{section}:\n  {key}: {value}\n")
    assert load_config(path)[section][key] == value


def test_every_numeric_value_of_the_shipped_configs_has_a_range():
    """A new numeric key cannot be added without saying its range."""
    from maghand.config import RANGES, SHIPPED_DIR

    for name in ("paper", "general"):
        config = load_config(SHIPPED_DIR / f"{name}.yaml")
        assert config["kind"] == name
        for section, values in config.items():
            if not isinstance(values, dict):
                continue
            for key, value in values.items():
                items = value if isinstance(value, list) else [value]
                if any(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
                    assert f"{section}.{key}" in RANGES, f"{name}.yaml: {section}.{key} has no range"


@pytest.mark.parametrize(
    "content, refusal",
    [
        (b"base: {b}\n", "already in its chain"),  # a -> b -> a
        (b"base: {a}\n", "already in its chain"),
        (b"base: {folder}\n", "is a directory"),
        (b"base: paper\n\xff\xfe\x00training: 1\n", "not UTF-8"),
        (b"- just\n- a list\n", "expected a mapping of sections"),
    ],
)
def test_base_cycles_directories_and_binary_files_are_refused(tmp_path, content, refusal):
    a, b, folder = tmp_path / "a.yaml", tmp_path / "b.yaml", tmp_path / "dir.yaml"
    b.write_text(f"base: {a}\n")
    folder.mkdir()
    names = {b"{a}": a, b"{b}": b, b"{folder}": folder}
    for name, path in names.items():
        content = content.replace(name, str(path).encode())
    a.write_bytes(content)
    with pytest.raises(ConfigError, match=refusal):
        load_config(a)


def test_train_exits_2_and_leaves_nothing_behind_for_negative_epochs(tmp_path):
    config = tmp_path / "bad.yaml"
    config.write_text("base: paper\ntraining:\n  epochs: -5\n")
    result = subprocess.run(
        reproduce_command("train.py", tmp_path, "--config", str(config), "--run", "neg"),
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and "training.epochs" in result.stderr
    assert not (tmp_path / "models").exists() and not (tmp_path / "results").exists()


def test_a_configuration_names_its_kind(tmp_path):
    from maghand.config import run_kind

    path = tmp_path / "c.yaml"
    path.write_text("base: paper\nkind: general\n")
    with pytest.raises(ConfigError, match="unknown section 'data'"):
        load_config(path)  # a general run checked against the generalist's keys
    path.write_text("base: paper\nkind: streamed\n")
    with pytest.raises(ConfigError, match="'kind' must be one of paper, general, got 'streamed'"):
        load_config(path)
    full = {k: v for k, v in load_config("paper").items() if k != "kind"}
    path.write_text(yaml.safe_dump(full))
    with pytest.raises(ConfigError, match="missing section 'kind'"):
        load_config(path)
    # a run's configuration written before the key existed: its sections say
    assert run_kind(full) == "paper" and run_kind({**full, "stream": {}}) == "general"
    with pytest.raises(ConfigError, match="missing key 'kind'"):
        run_kind({"data": {}})


def test_settings_from_fills_every_field_and_refuses_an_option_it_has_no_field_for():
    """Parsed options become the settings of their names (the logging options and those left aside apart); an
    option the settings do not name is refused, naming it, instead of silently dropped."""
    import argparse
    from dataclasses import dataclass

    from maghand.config import settings_from

    @dataclass(frozen=True)
    class Settings:
        port: str
        rate_hz: float = 30.0

    options = argparse.Namespace(port="loop://", rate_hz=60.0, verbose=True, quiet=False, command="server")
    assert settings_from(Settings, options, leave=("command",)) == Settings("loop://", 60.0)
    assert settings_from(Settings, argparse.Namespace(port="x")) == Settings("x")  # a default kept
    with pytest.raises(TypeError, match=r"Settings has no setting for the option\(s\) --command"):
        settings_from(Settings, options)  # a subcommand's name is not a setting unless left aside
    with pytest.raises(TypeError, match="--max-poses, --stale-s"):
        settings_from(Settings, argparse.Namespace(port="x", stale_s=1.0, max_poses=3))


def test_every_option_of_the_live_and_record_commands_is_a_setting():
    """``maghand live`` and ``maghand record server|client`` turn their options into settings whole: none is
    dropped on the way (settings_from would refuse it)."""
    from maghand.cli import live, record
    from maghand.config import settings_from
    from maghand.live.settings import AdapterSettings
    from maghand.record.client import ClientSettings
    from maghand.record.server import ServerSettings

    settings = settings_from(AdapterSettings, live.build_parser().parse_args(["--port", "loop://", "--lag", "2"]))
    assert (settings.port, settings.lag, settings.status) == ("loop://", 2, 0.0)
    parser = record.build_parser()
    server = settings_from(ServerSettings, parser.parse_args(["server", "--im3d", "loop://"]), leave=("command",))
    assert (server.im3d, server.status, server.duration) == ("loop://", 1.0, None)
    client = parser.parse_args(["client", "--out", "c.h5", "--duration", "5"])
    assert settings_from(ClientSettings, client, leave=("command", "overwrite")).duration == 5.0
