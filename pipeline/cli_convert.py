"""`monobev-data convert kitti|sav`: thin commands over :mod:`monobev_data.pipeline.convert`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from . import convert as C
from .clitools import fail, report

app = typer.Typer(help="Convert a native dataset (KITTI, SAV) into monobev shards.", no_args_is_help=True)

ShardSize = Annotated[int, typer.Option(min=1, help="Samples (objects) per shard; frames are never split.")]
Workers = Annotated[Optional[int], typer.Option(min=1, help="Worker processes (default: the CPU count).")]
OnError = Annotated[str, typer.Option(help="fail: stop, exit 1, write no manifest. skip: convert the rest, list rejects in OUT/rejects.jsonl.")]
ImageFormat = Annotated[str, typer.Option(help="Crop encoding: jpg or png.")]
Quality = Annotated[int, typer.Option(min=1, max=100, help="JPEG quality of the crops.")]
Out = Annotated[Path, typer.Argument(file_okay=False, help="Output folder (created).")]


def _classes(text: Optional[str]):
    return tuple(c.strip() for c in text.split(",") if c.strip()) if text else None


@app.command("kitti")
def kitti_cmd(
    src: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="KITTI object root (holds training/ and ImageSets/).")],
    out: Out,
    split: Annotated[Optional[str], typer.Option(help="Comma-separated split names read from SRC/ImageSets/NAME.txt (default: every frame under SRC/training, split 'training').")] = None,
    split_file: Annotated[Optional[list[Path]], typer.Option(exists=True, dir_okay=False, help="A split list file (one frame id a line); split name = file stem. Repeatable.")] = None,
    classes: Annotated[Optional[str], typer.Option(help="Comma-separated classes to keep (default: every labeled class except DontCare).")] = None,
    shard_size: ShardSize = C.DEFAULT_SHARD_SIZE,
    workers: Workers = None,
    on_error: OnError = "fail",
    image_format: ImageFormat = "jpg",
    quality: Quality = 95,
):
    """Convert a KITTI object tree: one 224x224 crop and annotation per labeled object."""
    with fail():
        opts = C.Options("kitti", _classes(classes), shard_size, on_error, image_format, quality)
        names = [s.strip() for s in split.split(",") if s.strip()] if split else None
        manifest = C.convert_kitti(src, out, opts, splits=names, split_files=split_file, workers=workers or C.default_workers())
    report(out, manifest)


@app.command("sav")
def sav_cmd(
    src: Annotated[Path, typer.Argument(exists=True, help="An SAV annotation file, or a folder searched recursively for *.txt annotation files.")],
    out: Out,
    split: Annotated[str, typer.Option(help="Split name of the output shards.")] = "train",
    shard_size: ShardSize = C.DEFAULT_SHARD_SIZE,
    workers: Workers = None,
    on_error: OnError = "fail",
    image_format: ImageFormat = "jpg",
    quality: Quality = 95,
):
    """Convert SAV annotations: frontal and bird's-eye 224x224 crops per vehicle line."""
    with fail():
        opts = C.Options("sav", None, shard_size, on_error, image_format, quality)
        manifest = C.convert_sav(src, out, opts, split=split, workers=workers or C.default_workers())
    report(out, manifest)
