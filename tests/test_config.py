"""The typed configuration: every override and every file is checked against the field types, at the door."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from trainer.training.config import ConfigError, TrainConfig, apply_overrides, config_diff, load_config

ROOT = Path(__file__).resolve().parents[1]


def over(*items):
    return load_config("synthetic-cpu", list(items))


@pytest.mark.parametrize("text, value", [("False", False), ("false", False), ("FALSE", False), ("true", True),
                                         ("True", True)])
def test_booleans_take_true_or_false_in_any_case(text, value):
    assert over(f"train.use_deepsim={text}").train.use_deepsim is value


@pytest.mark.parametrize("text", ["0", "1", "yes", "no", "off", "", "Falsey"])
def test_booleans_take_nothing_else(text):
    with pytest.raises(ConfigError, match=rf"^config key train.use_deepsim: '{text}' is not a boolean \(true or "
                                          r"false\)$"):
        over(f"train.use_deepsim={text}")


def test_numbers_must_parse_as_their_kind():
    assert over("train.lr=1e-3").train.lr == 1e-3 and isinstance(over("train.lr=1").train.lr, float)
    assert over("train.batch_size=8").train.batch_size == 8
    for item, msg in (("train.lr=1e-3x", "config key train.lr: '1e-3x' is not a number"),
                      ("train.lr=nan", "config key train.lr: 'nan' is not a number"),
                      ("train.batch_size=1.5", "config key train.batch_size: '1.5' is not an integer"),
                      ("train.batch_size=true", "config key train.batch_size: 'true' is not an integer")):
        with pytest.raises(ConfigError, match=f"^{msg}$".replace(".", r"\.")):
            over(item)


def test_lists_stay_lists_and_optional_values_take_null():
    c = over("pool.connect=tcp/h:7447", "deepsim.hidden=[256,128]", "data.max_train_samples=none",
             "data.mano_dir=null")
    assert c.pool.connect == ["tcp/h:7447"]  # one endpoint, not its characters
    assert over("pool.connect=tcp/a:7447,tcp/b:7447").pool.connect == ["tcp/a:7447", "tcp/b:7447"]
    assert over('pool.connect=["tcp/a:7447"]').pool.connect == ["tcp/a:7447"]
    assert c.deepsim.hidden == [256, 128] and c.data.max_train_samples is None and c.data.mano_dir is None
    assert over("data.max_train_samples=12").data.max_train_samples == 12
    with pytest.raises(ConfigError, match=r"config key deepsim.hidden\[1\]: 'x' is not an integer"):
        over("deepsim.hidden=[256,x]")
    with pytest.raises(ConfigError, match="config key train.batch_size: 'none' is not an integer"):
        over("train.batch_size=none")


def test_choices_and_unknown_keys_are_named():
    with pytest.raises(ConfigError, match="config key deepsim.variant: 'mlp' is not one of mlp_s, mlp_t, mlp_rt, "
                                          "lstm_t"):
        over("deepsim.variant=mlp")
    with pytest.raises(ConfigError, match=r"unknown config key 'train.nope' \(known in \[train\]: seed, "):
        over("train.nope=1")
    with pytest.raises(ConfigError, match="unknown config key 'nope'"):
        over("nope=1")
    with pytest.raises(ConfigError, match="is not section.key=value"):
        over("train.lr")
    assert over("out_dir=elsewhere").out_dir == "elsewhere"


def test_files_are_checked_like_overrides(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("train:\n  use_deepsim: false\n  lr: 1e-3\n  joint_steps: 5\npool:\n  connect: tcp/h:7447\n")
    c = load_config(str(good))
    # YAML 1.1 reads 1e-3 as a string: a float field parses it; a single endpoint becomes a list of one
    assert c.train.use_deepsim is False and c.train.lr == 1e-3 and c.train.joint_steps == 5
    assert c.pool.connect == ["tcp/h:7447"]
    for text, msg in (("train:\n  joint_steps: five\n", "config key train.joint_steps: 'five' is not an integer"),
                      ("train:\n  use_deepsim: 0\n", "config key train.use_deepsim: 0 is not a boolean"),
                      ("train:\n  lr: [1]\n", r"config key train.lr: \[1\] is not a number"),
                      ("train:\n  nope: 1\n", "unknown config key train.nope"),
                      ("trian:\n  lr: 1\n", "unknown config section or key 'trian'"),
                      ("train: 3\n", r"\[train\] must be a mapping"),
                      ("- 1\n", "expected a mapping of sections"),
                      ("train: {lr: [\n", "not valid YAML")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            load_config(str(bad))
    js = tmp_path / "c.json"
    js.write_text('{"train": {"use_deepsim": "false"}}')
    assert load_config(str(js)).train.use_deepsim is False
    js.write_text('{"train": {"use_deepsim": "nein"}}')
    with pytest.raises(ConfigError, match="config key train.use_deepsim: 'nein'"):
        load_config(str(js))


def test_the_yaml_round_trips_and_the_diff_names_what_changed(tmp_path):
    c = over("train.use_deepsim=false", "deepsim.hidden=[64,32]", "pool.connect=tcp/h:7447")
    path = tmp_path / "c.yaml"
    path.write_text(c.to_yaml())
    assert load_config(str(path)).to_dict() == c.to_dict()
    assert config_diff(c, apply_overrides(c, ["train.lr=0.5", "model.skips=false"])) == [
        "model.skips: True -> False", "train.lr: 0.001 -> 0.5"]
    assert config_diff(c, c) == []
    assert TrainConfig.from_dict({}).to_dict() == TrainConfig().to_dict()
    mutated = load_config("synthetic-cpu")
    mutated.train.lr = 9.0
    assert load_config("synthetic-cpu").train.lr == 1e-3  # the named configurations are handed out as copies


def trainer_cli(*args):
    return subprocess.run([sys.executable, "-m", "trainer", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=120)


def test_the_cli_refuses_a_bad_value_with_one_line_and_exit_2(tmp_path):
    for item in ("train.lr=1e-3x", "train.use_deepsim=0", "train.nope=1"):
        p = trainer_cli("train", "--config", "synthetic-cpu", item, f"out_dir={tmp_path / 'never'}")
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("trainer: error: "), p.stderr
        assert item.split("=")[0] in p.stderr
    assert not (tmp_path / "never").exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  batch_size: many\n")
    p = trainer_cli("train", "--config", str(bad))
    assert p.returncode == 2 and p.stderr.strip() == (f"trainer: error: {bad}: config key train.batch_size: 'many' "
                                                      "is not an integer")


def test_print_config_prints_the_resolved_configuration():
    p = trainer_cli("train", "--config", "dexycb", "train.use_deepsim=false", "--print-config")
    assert p.returncode == 0, p.stderr
    d = yaml.safe_load(p.stdout)
    assert d["name"] == "dexycb" and d["train"]["use_deepsim"] is False and d["model"]["backbone"] == "resnet34"
