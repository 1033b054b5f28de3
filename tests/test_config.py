"""Configuration files: validated key by key, found when installed, extended with `base:`."""

import subprocess
import sys
from pathlib import Path

import pytest

from maghand.config import ConfigError, load_config, resolve

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_configs_load():
    assert load_config()["training"]["epochs"] == 400
    assert load_config("configs/general.yaml")["model"]["architecture"] in ("paper", "scale_free", "per_marker")


@pytest.mark.parametrize("text, words", [
    ("base: paper\ntraining:\n  optimzer: adam\n", "unknown key 'training.optimzer'"),
    ("base: paper\ntraining:\n  epochs: many\n", "'training.epochs' must be an integer"),
    ("base: paper\ntraning:\n  epochs: 3\n", "unknown section 'traning'"),
    ("data:\n  dir: x\n", "missing"),
    ("base: paper\nmodel:\n  conv_filters: [1, two]\n", "'model.conv_filters' must be a list"),
])
def test_a_wrong_config_names_the_key_and_the_file(tmp_path, text, words):
    path = tmp_path / "mine.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="mine.yaml") as err:
        load_config(path)
    assert words in str(err.value)


def test_train_exits_2_on_a_misspelt_key(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("base: paper\ntraining:\n  learning_rte: 0.01\n")
    done = subprocess.run([sys.executable, "reproduce/train.py", "--config", str(path), "--quick",
                           "--models-dir", str(tmp_path / "m"), "--results-dir", str(tmp_path / "r")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "typo.yaml" in done.stderr and "training.learning_rte" in done.stderr
    assert not (tmp_path / "m").exists()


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
