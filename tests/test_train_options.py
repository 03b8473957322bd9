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
    (["lrate=0.1"], r"^'lrate' is not an option --set can change; one of data, split, .*, lr, .*, position$"),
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
