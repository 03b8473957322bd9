"""``monobev-data synth kitti|sav OUT``: write synthetic scenes in a native dataset layout."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import Quiet, Workers, default_workers, fail, lazy, new_app

scenes = lazy("..synth.scenes", __package__)
writers = lazy("..synth.writers", __package__)

app = new_app("Synthetic, geometry-consistent scenes written in the native KITTI or SAV layout.")

Out = Annotated[Path, typer.Argument(file_okay=False, help="Output folder (created).")]
Frames = Annotated[int, typer.Option(min=1, help="Number of frames (SAV: frontal/bird's-eye pairs).")]
Seed = Annotated[int, typer.Option(help="Random seed: same seed, frames and size give the same bytes.")]
Size = Annotated[Optional[str], typer.Option(help="Image size WxH (default: KITTI 1242x375, SAV 1920x1080).")]


def _size(text: str | None, default: tuple[int, int]) -> tuple[int, int]:
    if text is None:
        return default
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise typer.BadParameter(f"must look like WIDTHxHEIGHT (e.g. 1242x375), got {text!r}", param_hint="'--size'")
    size = int(m.group(1)), int(m.group(2))
    if min(size) < writers.MIN_SIZE:
        raise typer.BadParameter(f"must be at least {writers.MIN_SIZE}x{writers.MIN_SIZE}, got {text!r}", param_hint="'--size'")
    return size


def _run(writer, out: Path, frames: int, seed: int, size, workers: int | None, quiet_flag: bool) -> None:
    with fail():
        s = writer(out, frames, seed, size=size, workers=workers or default_workers(), progress=not quiet_flag)
    counts = s.get("objects") or {"vehicles": s.get("vehicles", 0)}
    typer.echo(f"{s['dataset']}: {s['frames']} frames {s['size'][0]}x{s['size'][1]} -> {out} "
               f"({', '.join(f'{k} {v}' for k, v in counts.items())}; {s['frames_per_second']} frames/s)")


@app.command("kitti")
def kitti_cmd(out: Out, frames: Frames = 100, seed: Seed = 0, size: Size = None, workers: Workers = None,
              quiet_flag: Quiet = False):
    """KITTI object layout: training/{image_2,label_2,calib}, ImageSets/{train,val,trainval}.txt."""
    _run(writers.write_kitti, out, frames, seed, _size(size, scenes.KITTI_SIZE), workers, quiet_flag)


@app.command("sav")
def sav_cmd(out: Out, frames: Frames = 100, seed: Seed = 0, size: Size = None, workers: Workers = None,
            quiet_flag: Quiet = False):
    """SAV layout: NNNNNN.jpg + NNNNNN_b.jpg + annotations.txt (part-KKKK/ folders from 5000 frames)."""
    _run(writers.write_sav, out, frames, seed, _size(size, scenes.SAV_SIZE), workers, quiet_flag)
