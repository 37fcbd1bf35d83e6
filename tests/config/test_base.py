import pytest

from topmos.config import Config, ConfigError


class Inner(Config):
    epochs: int = 50
    lr: float = 5e-5


class Outer(Config):
    name: str = "x"
    train: Inner = Inner()


def test_defaults_yaml_and_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("train:\n  epochs: 3\n")
    cfg = Outer.load(f, ["train.lr=0.1", "name=abc"])
    assert cfg.train.epochs == 3 and cfg.train.lr == 0.1 and cfg.name == "abc"
    assert Outer.load().train.epochs == 50


def test_unknown_key_and_bad_value_name_the_file(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("train:\n  epoch: 3\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        Outer.load(f)
    with pytest.raises(ConfigError, match="invalid config"):
        Outer.load(None, ["train.epochs=abc"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        Outer.load(None, ["train.epochs"])
    with pytest.raises(ConfigError, match="not found"):
        Outer.load(tmp_path / "missing.yaml")
