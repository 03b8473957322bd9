"""Recipes as data (train/recipes/*.toml, --recipe NAME|FILE) and the options they fill."""

from __future__ import annotations

import tomllib

import pytest
from typer.testing import CliRunner

from conftest import ROOT
from monobev_data.pipeline.cli import app
from monobev_data.train.config import TrainConfig
from monobev_data.train.options import read_recipe, recipe_keys, recipe_names

# The recipes as train/trainer.py's RECIPES held them before they became files (and as
# docs/training-results.md describes them): a run's values must not change.
# position joined them later: BR-4's location (the paper's, what every run had), br3 in learn
# since the bench-learn rows of issue 31.3; then br3_input: the paper's feat+enc (every run's
# before), enc in learn since issue 31.4's rows; then BR-3's size: ModelConfig's 1024 x 8 (every
# run's before), 256 x 4 in learn with 200 stage-1 epochs (60 before) since issue 31.4's KITTI seeds.
_PAPER = dict(optimizer="sgd", lr=0.01, schedule="step", lr_step=100, weight_decay=0.0, grad_clip=0.0, augment=True,
              dropout=0.25, cache_features=False, standardize_features=False, position="br4", br3_input="feat+enc",
              top_hidden=1024, top_layers=8)
_HEADS = dict(optimizer="adamw", lr=1e-3, schedule="cosine", lr_step=100, weight_decay=1e-4, grad_clip=1.0,
              augment=False, dropout=0.0, cache_features=True, standardize_features=False, position="br3",
              br3_input="enc", top_hidden=256, top_layers=4)
_BACKBONE = dict(optimizer="adamw", lr=1e-3, schedule="cosine", lr_step=100, weight_decay=1e-4, grad_clip=0.0,
                 augment=True, dropout=0.0, cache_features=False, standardize_features=False, position="br3",
                 br3_input="enc", top_hidden=256, top_layers=4)
BEFORE = {"learn": {0: {**_BACKBONE, "epochs": 30}, 1: {**_HEADS, "epochs": 200}, 2: {**_HEADS, "epochs": 40}},
          "paper": {0: {**_PAPER, "epochs": 30}, 1: {**_PAPER, "epochs": 400}, 2: {**_PAPER, "epochs": 120}}}

runner = CliRunner()


def test_packaged_recipes_are_the_values_runs_had():
    assert recipe_names() == ("learn", "paper")
    for name, stages in BEFORE.items():
        got = read_recipe(name, TrainConfig)
        assert got == stages, name
        for stage, values in stages.items():
            assert {k: type(v) for k, v in got[stage].items()} == {k: type(v) for k, v in values.items()}
            init = {"init": "ck.pt"} if stage == 2 else {}
            cfg = TrainConfig(stage=stage, data=["x"], recipe=name, **init)
            assert {k: getattr(cfg, k) for k in values} == values, (name, stage)


def test_recipes_are_package_data():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "*.toml" in data["monobev_data.train.recipes"]
    assert sorted(p.name for p in (ROOT / "train" / "recipes").glob("*.toml")) == ["learn.toml", "paper.toml"]


def test_a_recipe_file_with_a_base_and_a_stage_table(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('base = "learn"\nlr = 5e-4\n[stage1]\nepochs = 3\ngrad_clip = 2\n')
    got = read_recipe(str(f), TrainConfig)
    assert got[1] == {**BEFORE["learn"][1], "lr": 5e-4, "epochs": 3, "grad_clip": 2.0}
    assert got[0] == {**BEFORE["learn"][0], "lr": 5e-4} and got[2] == {**BEFORE["learn"][2], "lr": 5e-4}
    cfg = TrainConfig(stage=1, data=["x"], recipe=str(f), epochs=7)
    assert (cfg.epochs, cfg.lr, cfg.grad_clip, cfg.recipe) == (7, 5e-4, 2.0, str(f))  # a given option wins
    whole = tmp_path / "whole.toml"
    whole.write_text("\n".join(f"{k} = {str(v).lower() if isinstance(v, bool) else repr(v)}"
                               for k, v in _PAPER.items()) + "\nepochs = 5\n")
    assert read_recipe(str(whole), TrainConfig) == {s: {**_PAPER, "epochs": 5} for s in (0, 1, 2)}


@pytest.mark.parametrize("text, match", [
    ('base = "learn"\nepoch = 3\n', r"mine\.toml: unknown key 'epoch'; a recipe sets epochs, optimizer, .*\[stage0\]"),
    ('base = "learn"\n[stage1]\nbatch_size = 3\n', r"mine\.toml: \[stage1\] unknown key 'batch_size'; a recipe sets"),
    ('base = "learn"\nepochs = "60"\n', r"mine\.toml: epochs takes an integer, got '60'"),
    ('base = "learn"\nepochs = true\n', r"mine\.toml: epochs takes an integer, got True"),
    ('base = "learn"\n[stage2]\nlr = "fast"\n', r"mine\.toml: \[stage2\] lr takes a number, got 'fast'"),
    ('base = "learn"\ncache_features = 1\n', r"mine\.toml: cache_features takes true or false, got 1"),
    ('base = "learn"\noptimizer = "adam"\n', r"mine\.toml: optimizer 'adam' is not one of \['sgd', 'adamw'\]"),
    ('base = "learn"\nepochs = 0\n', r"mine\.toml: epochs must be >= 1, got 0"),
    ('base = "learn"\ndropout = 0.99\n', r"mine\.toml: dropout must be 0.0..0.95, got 0.99"),
    ('base = "fast"\n', r"mine\.toml: base 'fast' is not one of \['learn', 'paper'\]"),
    ("lr = 0.1\n", r"mine\.toml: \[stage0\] sets no epochs, optimizer, schedule, .* \(a recipe sets every one of"),
    ("lr = = 1\n", r"mine\.toml: not TOML"),
])
def test_bad_recipe_files_are_one_line(tmp_path, text, match):
    (tmp_path / "mine.toml").write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        read_recipe(str(tmp_path / "mine.toml"), TrainConfig)
    assert "\n" not in str(e.value)


def test_unknown_recipe_names_and_missing_files(tmp_path):
    with pytest.raises(ValueError, match=r"recipe 'fast' is not one of \['learn', 'paper'\] \(or a \.toml file\)"):
        read_recipe("fast", TrainConfig)
    with pytest.raises(FileNotFoundError, match="recipe file not found: .*none.toml"):
        read_recipe(str(tmp_path / "none.toml"), TrainConfig)
    # a resolved config (every recipe key given) reads no file, but a name must still be one
    given = {k: v for k, v in BEFORE["learn"][1].items()}
    assert TrainConfig(stage=1, data=["x"], recipe=str(tmp_path / "gone.toml"), **given).lr == 1e-3
    with pytest.raises(ValueError, match="recipe 'fast' is not one of"):
        TrainConfig(stage=1, data=["x"], recipe="fast", **given)
    assert set(recipe_keys(TrainConfig)) == set(BEFORE["learn"][1])


def test_cli_recipe_file_and_refusals(tmp_path, monkeypatch):
    from monobev_data.train import trainer

    seen = []
    monkeypatch.setattr(trainer, "train", lambda cfg: seen.append(cfg))
    f = tmp_path / "mine.toml"
    f.write_text('base = "paper"\n[stage1]\nepochs = 2\n')
    base = ["train", "stage1", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--backbone", "resnet18"]
    r = runner.invoke(app, [*base, "--recipe", str(f), "--lr", "0.5"])
    assert r.exit_code == 0, r.output
    assert (seen[-1].recipe, seen[-1].epochs, seen[-1].optimizer, seen[-1].lr) == (str(f), 2, "sgd", 0.5)
    r = runner.invoke(app, [*base, "--recipe", "paper"])
    assert r.exit_code == 0 and seen[-1].epochs == 400 and seen[-1].dropout == 0.25
    f.write_text('base = "paper"\n[stage1]\nepochs = "two"\n')
    r = runner.invoke(app, [*base, "--recipe", str(f)])
    assert r.exit_code == 2 and "mine.toml: [stage1] epochs takes an integer, got 'two'" in r.output, r.output
    r = runner.invoke(app, [*base, "--recipe", "fast"])
    assert r.exit_code == 2 and "recipe 'fast' is not one of ['learn', 'paper']" in r.output
    assert "Traceback" not in r.output and len(seen) == 2


def test_the_position_is_the_recipes_and_paper_keeps_br4s():
    """learn reads x and z off BR-3's top box, paper keeps BR-4's X, Y, Z (Eq. 1); --position
    wins over both, and a config saved before position was a run option keeps its model's."""
    from monobev_data.train.config import TrainConfig

    base = dict(stage=1, data=["d"], backbone="resnet18")
    assert TrainConfig(**base).model.position == "br3"
    assert TrainConfig(**base, recipe="paper").model.position == "br4"
    assert TrainConfig(**base, recipe="paper", position="fit2d").model.position == "fit2d"
    old = TrainConfig(**base, model={"backbone": "resnet18", "position": "br4"})
    assert (old.position, old.model.position) == ("br4", "br4")
    with pytest.raises(ValueError, match=r"position 'top' is not one of \['br4', 'fit2d', 'br3'\]"):
        TrainConfig(**base, position="top")


def test_br3_input_is_the_recipes_and_paper_keeps_feat_enc():
    """learn's BR-3 sees the front box's encoding alone, paper's concat(feature, encoding);
    --br3-input wins over both, and a config saved before it was a run option keeps its model's."""
    base = dict(stage=1, data=["d"], backbone="resnet18")
    assert TrainConfig(**base).model.br3_input == "enc"
    assert TrainConfig(**base, recipe="paper").model.br3_input == "feat+enc"
    assert TrainConfig(**base, br3_input="feat+enc").model.br3_input == "feat+enc"
    old = TrainConfig(**base, model={"backbone": "resnet18", "br3_input": "feat+enc"})
    assert (old.br3_input, old.model.br3_input) == ("feat+enc", "feat+enc")
    assert TrainConfig(**base, model={"backbone": "resnet18"}).model.br3_input == "enc"  # nothing saved: the recipe's
    with pytest.raises(ValueError, match=r"br3_input 'box' is not one of \['feat\+enc', 'enc'\]"):
        TrainConfig(**base, br3_input="box")


def test_br3_size_is_the_recipes_and_paper_keeps_eight_layers():
    """learn's BR-3 is 256 wide and 4 layers, paper's 1024 x 8; --set wins over both, and a
    config saved before they were run options keeps its model's."""
    base = dict(stage=1, data=["d"], backbone="resnet18")
    size = lambda c: (c.top_hidden, c.top_layers, c.model.top_hidden, c.model.top_layers)  # noqa: E731
    assert size(TrainConfig(**base)) == (256, 4, 256, 4)
    assert size(TrainConfig(**base, recipe="paper")) == (1024, 8, 1024, 8)
    assert size(TrainConfig(**base, recipe="paper", top_layers=3)) == (1024, 3, 1024, 3)
    old = TrainConfig(**base, model={"backbone": "resnet18", "top_hidden": 1024, "top_layers": 8})
    assert size(old) == (1024, 8, 1024, 8)
    with pytest.raises(ValueError, match=r"^top_layers must be >= 1, got 0$"):
        TrainConfig(**base, top_layers=0)
    r = runner.invoke(app, ["train", "stage1", "--data", "d", "--out", "o", "--set", "top_hidden=wide"])
    assert r.exit_code != 0 and "top_hidden takes an integer, got 'wide'" in r.output and "Traceback" not in r.output
