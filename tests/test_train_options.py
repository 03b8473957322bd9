"""The training options as one source: the config fields, ``--set key=value``, and the train
commands' flags built from the fields."""

from __future__ import annotations

import pytest

from monobev_data.train.config import ModelConfig, TrainConfig
from monobev_data.train.options import options, parse_sets, settable


def test_set_parses_by_the_fields_type():
    got = parse_sets(["lr=0.5", "epochs=3", "augment=no", "cache_features=ON", "split=none", "val_data=a, b",
                      "top_hidden=64", "yaw=alpha", "lr_gamma=1"], TrainConfig, ModelConfig)
    assert got == {"lr": 0.5, "epochs": 3, "augment": False, "cache_features": True, "split": None,
                   "val_data": ["a", "b"], "top_hidden": 64, "yaw": "alpha", "lr_gamma": 1.0}
    assert type(got["lr_gamma"]) is float and type(got["epochs"]) is int
    assert parse_sets([], TrainConfig, ModelConfig) == {}


def test_set_reaches_every_option_field_but_the_fixed_ones():
    owners = settable(TrainConfig, ModelConfig)
    assert set(owners) == (set(options(TrainConfig)) | set(options(ModelConfig))) - {"recipe"}
    # TrainConfig's backbone and dropout are the run's; the model's are set from them
    assert owners["backbone"] is TrainConfig and owners["dropout"] is TrainConfig and owners["yaw"] is ModelConfig


@pytest.mark.parametrize("items, match", [
    (["lr"], r"^'lr' is not key=value$"),
    (["=3"], r"^'=3' is not key=value$"),
    (["lrate=0.1"], r"^'lrate' is not an option --set can change; one of data, split, .*, lr, .*, position, .*, depth_form$"),
    (["recipe=paper"], r"^'recipe' is not an option --set can change"),
    (["stage=2"], r"^'stage' is not an option --set can change"),
    (["lr=fast"], r"^lr takes a number, got 'fast'$"),
    (["epochs=1.5"], r"^epochs takes an integer, got '1.5'$"),
    (["epochs=none"], None),  # unset: the recipe's
    (["augment=maybe"], r"^augment takes true or false, got 'maybe'$"),
    (["batch_size=none"], r"^batch_size takes an integer, got 'none'$"),
    (["optimizer=adam"], r"^optimizer 'adam' is not one of \['sgd', 'adamw'\]$"),
    (["image_size=16"], r"^image_size must be 32\.\.1024, got 16$"),
    (["top_layers=0"], r"^top_layers must be >= 1, got 0$"),
    (["lr=0.1", "lr=0.2"], r"^lr is set twice$"),
])
def test_set_refusals_are_one_line(items, match):
    if match is None:
        assert parse_sets(items, TrainConfig, ModelConfig) == {"epochs": None}
        return
    with pytest.raises(ValueError, match=match):
        parse_sets(items, TrainConfig, ModelConfig)


def test_every_field_is_checked_in_python_too():
    with pytest.raises(ValueError, match="keep_checkpoints must be 1..2, got 3"):
        TrainConfig(stage=1, data=["x"], keep_checkpoints=3)
    with pytest.raises(ValueError, match=r"br4_input 'top' is not one of \['feat\+top'"):
        ModelConfig(br4_input="top")
    with pytest.raises(ValueError, match="dropout must be in"):
        ModelConfig(dropout=1.0)


# --- the train commands' flags, built from the fields ---------------------------------------

_BOTH = ("--data --out --recipe --epochs --batch-size --optimizer --lr --schedule --lr-step --momentum --weight-decay "
         "--grad-clip --val-data --augment --no-augment --workers --resume --seed --split --val-split --max-steps "
         "--device --version --val-version --keep-checkpoints --cache-dir --cache-limit --prefetch-bytes --io-timeout "
         "--set -q --quiet").split()
# The flags the commands had when they were written out by hand (README and tests use them), plus --set.
FLAGS = {
    "backbone": {*_BOTH, "--backbone", "--backbone-weights", "--image-size"},
    "stage1": {*_BOTH, "--backbone", "--backbone-weights", "--image-size", "--dropout", "--cache-features",
               "--no-cache-features", "--views", "--standardize-features", "--no-standardize-features",
               "--br3-input", "--init"},
    "stage2": {*_BOTH, "--init", "--dropout", "--cache-features", "--no-cache-features", "--views", "--br4-input",
               "--yaw", "--depth-loss-weight", "--position", "--depth-form"},
}


@pytest.fixture(scope="module")
def train_group():
    from monobev_data.pipeline.cli import command

    return command().commands["train"].loaded()  # deferred (cli.DEFERRED): built from its module


def test_the_commands_keep_their_flags(train_group):
    for name, want in FLAGS.items():
        got = {o for p in train_group.commands[name].params for o in (*p.opts, *p.secondary_opts)} - {"-h", "--help"}
        assert got == want, (name, got ^ want)
    required = {name: {p.name for p in c.params if p.required} for name, c in train_group.commands.items()}
    assert required == {"backbone": {"data", "out"}, "stage1": {"data", "out"}, "stage2": {"data", "out", "init"}}


def test_flag_help_and_bounds_come_from_the_field(train_group):
    stage1 = {p.name: p for p in train_group.commands["stage1"].params}
    for name in ("lr", "image_size", "cache_dir", "br3_input", "io_timeout"):
        f = {**options(TrainConfig), **options(ModelConfig)}[name]
        assert stage1[name].help.startswith(f.metadata["help"]), name
    assert "Default: the recipe's (learn: 200; paper: 400)." in stage1["epochs"].help
    stage2 = {p.name: p for p in train_group.commands["stage2"].params}
    assert "Default: the recipe's (learn: 40; paper: 120)." in stage2["epochs"].help


def _captured(monkeypatch):
    from monobev_data.train import trainer

    seen = []
    monkeypatch.setattr(trainer, "train", seen.append)
    return seen


def _invoke(*argv):
    from typer.testing import CliRunner

    from monobev_data.pipeline.cli import app

    return CliRunner().invoke(app, [str(a) for a in argv])


@pytest.mark.parametrize("stage, name", [(0, "backbone"), (1, "stage1"), (2, "stage2")])
def test_a_bare_command_is_the_dataclass_defaults(tmp_path, monkeypatch, stage, name):
    seen = _captured(monkeypatch)
    init = ["--init", tmp_path / "ck.pt"] if stage == 2 else []
    r = _invoke("train", name, "--data", tmp_path, "--out", tmp_path / "o", *init)
    assert r.exit_code == 0, r.output
    (cli,) = seen
    py = TrainConfig(stage=stage, data=[str(tmp_path)], out=str(tmp_path / "o"), workers=cli.workers,
                     init=str(tmp_path / "ck.pt") if stage == 2 else None)
    assert cli == py and cli.workers >= 1


def test_set_on_the_command_line(tmp_path, monkeypatch):
    seen = _captured(monkeypatch)
    base = ["train", "stage1", "--data", tmp_path, "--out", tmp_path / "o", "--backbone", "resnet18"]
    r = _invoke(*base, "--set", "lr_gamma=0.5", "--set", "top_hidden=64", "--set", "batch_size=5", "--set", "lr=0.3",
                "--set", "workers=0", "--set", "val_data=a,b")
    assert r.exit_code == 0, r.output
    c = seen[-1]
    assert (c.lr_gamma, c.model.top_hidden, c.batch_size, c.lr, c.workers, c.val_data) == (0.5, 64, 5, 0.3, 0, ["a", "b"])
    assert (c.epochs, c.model.top_layers) == (200, 4)  # the rest as the recipe has it
    for argv, line in [
        (["--lr", "0.1", "--set", "lr=0.3"], "lr is given twice: --lr and --set lr=..."),
        (["--set", "lrate=0.1"], "'lrate' is not an option --set can change; one of data,"),
        (["--set", "lr=abc"], "lr takes a number, got 'abc'"),
        (["--set", "top_layers=0"], "top_layers must be >= 1, got 0"),
        (["--image-size", "16"], "--image-size"),  # the field's bounds and choices, as Typer's usage errors
        (["--optimizer", "adam"], "'adam' is not one of"),
        (["--keep-checkpoints", "3"], "--keep-checkpoints"),
    ]:
        r = _invoke(*base, *argv)
        assert r.exit_code == 2 and line in r.output and "Traceback" not in r.output, (argv, r.output)
    assert len(seen) == 1


def test_stage2_flags_reach_the_model(tmp_path, monkeypatch):
    seen = _captured(monkeypatch)
    r = _invoke("train", "stage2", "--data", tmp_path, "--out", tmp_path / "o", "--init", tmp_path / "ck.pt",
                "--yaw", "alpha", "--position", "fit2d", "--depth-loss-weight", "0", "--no-cache-features")
    assert r.exit_code == 0, r.output
    m = seen[-1].model
    assert (m.yaw, m.position, m.depth_loss_weight, seen[-1].cache_features) == ("alpha", "fit2d", 0.0, False)
    r = _invoke("train", "stage2", "--data", tmp_path, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "--init" in r.output
