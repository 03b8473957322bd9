"""The house rules of the source tree: layers import one way, packages are all installed."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

from conftest import ROOT

# A package may import itself and packages of a lower rank only (docs/layout.md).
RANK = {
    "monobev_data": 0, "schemas": 0, "pipeline.errors": 0, "pipeline.storage": 0,
    "pipeline.sources": 1, "pipeline.geometry": 1,
    "pipeline.format": 2,
    "pipeline.convert": 3, "pipeline.eval": 3, "pipeline.synth": 3, "pipeline.viz": 3,
    "train": 4,
    "pipeline.cli": 5,
}
# Imports inside functions are allowed only where they save work: torch-backed layers in
# the CLI (``monobev-data --help`` and ``convert`` start without torch), optional extras, and
# Arrow's kernels (an append's committed keys: a conversion starts without them), and
# aiobotocore (s3fs's, present only with it, and only an S3 store needs its session).
LAZY_OK = ("monobev_data.train", "monobev_data.pipeline.format.stream", "ray", "datasets", "tqdm", "importlib.metadata",
           "pyarrow.compute", "aiobotocore.session")


def _modules():
    for p in sorted(ROOT.glob("pipeline/**/*.py")) + sorted(ROOT.glob("train/*.py")) + sorted(ROOT.glob("schemas/*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
        yield p, parts


def _package(parts: list[str]) -> str:
    """The RANK key of a module path (['pipeline', 'format', 'stream'] -> 'pipeline.format')."""
    for n in (2, 1):
        key = ".".join(parts[:n])
        if key in RANK:
            return key
    return "monobev_data"


def _imports(path: Path, parts: list[str]):
    """(absolute monobev_data-relative module parts, lineno, inside a function) of every import."""
    tree = ast.parse(path.read_text())
    in_func = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
               for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
    pkg = parts if path.name == "__init__.py" else parts[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1] if node.level > 1 else pkg
                target = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.startswith("monobev_data"):
                target = node.module.split(".")[1:]
            else:
                yield node.module, None, node.lineno, id(node) in in_func
                continue
            yield "monobev_data." + ".".join(target) if target else "monobev_data", target, node.lineno, id(node) in in_func
        elif isinstance(node, ast.Import):
            for a in node.names:
                target = a.name.split(".")[1:] if a.name.startswith("monobev_data") else None
                yield a.name, target, node.lineno, id(node) in in_func


def test_layers_import_downwards_only():
    bad = []
    for path, parts in _modules():
        mine = _package(parts)
        for name, target, line, _ in _imports(path, parts):
            if target is None:
                continue
            theirs = _package(target) if target else "monobev_data"
            if theirs != mine and RANK[theirs] >= RANK[mine]:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {mine} (rank {RANK[mine]}) imports {name} (rank {RANK[theirs]})")
    assert not bad, "\n".join(bad)


def test_only_the_cli_imports_train_and_lazy_imports_are_the_listed_ones():
    bad = []
    for path, parts in _modules():
        for name, target, line, lazy in _imports(path, parts):
            where = f"{path.relative_to(ROOT)}:{line}: {name}"
            if name and name.startswith("monobev_data.train") and parts[:2] != ["pipeline", "cli"] and parts[0] != "train":
                bad.append(where + " (only pipeline/cli may import train/)")
            if lazy and not (name or "").startswith(LAZY_OK):
                bad.append(where + " (an import inside a function)")
    assert not bad, "\n".join(bad)


def test_every_package_folder_is_installed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"monobev_data"} | {"monobev_data." + ".".join(p.parent.relative_to(ROOT).parts)
                                for top in ("pipeline", "train", "schemas") for p in (ROOT / top).rglob("__init__.py")}
    assert listed == found


def test_the_top_level_api_is_lazy():
    """``import monobev_data`` (and so the CLI) does not load torch; its reader names do."""
    import subprocess
    import sys

    code = ("import sys, monobev_data; assert 'torch' not in sys.modules; "
            "from monobev_data import open_dataset, to_tensors, collate, normalize_images; assert 'torch' in sys.modules; "
            "print(open_dataset.__module__, to_tensors.__module__, normalize_images.__module__)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["monobev_data.pipeline.format.stream"] + ["monobev_data.pipeline.format.tensors"] * 2
