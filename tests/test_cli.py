"""CLI conventions of the ecosystem: -h/--help, -V/--version, python -m, choices shown,
errors naming the flag as typed, one workers default, progress that behaves."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import monobev_data
from builders import car, kitti_tree
from monobev_data.pipeline import progress as P
from monobev_data.pipeline.cli import app
from monobev_data.pipeline.cli.common import default_workers

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def plain(text: str) -> str:
    """Rich's help boxes without colour codes and box characters."""
    return re.sub(r"\x1b\[[0-9;]*m|[│╭╮╰╯─]", " ", text)


@pytest.mark.parametrize("argv", [["-h"], ["--help"], ["convert", "-h"], ["convert", "kitti", "-h"], ["train", "-h"], ["eval-kitti", "-h"]])
def test_help_with_h_and_help(argv):
    r = run(*argv)
    assert r.exit_code == 0 and "Usage:" in r.output


def test_version_three_ways():
    assert re.fullmatch(r"\d+\.\d+\.\d+", monobev_data.__version__)
    for flag in ("-V", "--version"):
        r = run(flag)
        assert r.exit_code == 0 and r.output.splitlines()[0] == monobev_data.__version__
        assert r.output.splitlines()[1].startswith("decoders: ") and "OpenCV" in r.output  # the second line
    p = subprocess.run([sys.executable, "-m", "monobev_data", "--version"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.splitlines()[0] == monobev_data.__version__


def test_choices_are_shown_and_a_bad_choice_names_the_flag():
    text = " ".join(plain(run("convert", "kitti", "--help").output).split())
    for choice in ("fail|skip", "jpg|png", "local|ray"):  # Typer 0.29 shows <fail|skip>, older [fail|skip]
        assert choice in text, choice
    r = run("convert", "kitti", "/nowhere", "/tmp/x", "--on-error", "ignore")
    assert r.exit_code == 2 and "--on-error" in plain(r.output) and "'ignore' is not one of" in plain(r.output)
    assert "on_error" not in r.output


def test_one_workers_default(monkeypatch):
    assert default_workers() == len(os.sched_getaffinity(0))
    for argv in (["convert", "kitti", "--help"], ["convert", "sav", "--help"], ["synth", "kitti", "--help"], ["synth", "sav", "--help"]):
        assert "the CPU cores this process may use" in " ".join(plain(run(*argv).output).split()), argv


def test_a_one_process_conversion_sets_itself_up_as_a_worker(tmp_path, monkeypatch):
    # --workers 1 converts in the CLI's own process: it gets the pool workers' setup (one
    # OpenCV thread, freed memory kept); with a pool, the workers do and the driver does not
    from monobev_data.pipeline.cli import convert as cli_convert

    calls = []
    monkeypatch.setattr(cli_convert, "worker_setup", lambda: calls.append(1))
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)]})
    assert run("convert", "kitti", src, tmp_path / "one", "--workers", 1, "-q").exit_code == 0
    assert calls == [1]
    assert run("convert", "kitti", src, tmp_path / "two", "--workers", 2, "-q").exit_code == 0
    assert calls == [1]


def test_progress_is_plain_lines_off_a_terminal(capsys, monkeypatch):
    monkeypatch.setattr(P, "INTERVAL_S", 0.0)
    with P.bar("convert kitti", 4, "object") as b:
        for _ in range(4):
            b.update(1)
    err = capsys.readouterr().err
    assert "\r" not in err and err.splitlines()[-1].startswith("convert kitti: 4 of 4 objects (100%)")
    with P.bar("x", 2, enabled=False) as b:
        b.update(2)
    assert capsys.readouterr().err == ""


def test_quiet_and_the_summary(tmp_path, monkeypatch):
    monkeypatch.setattr(P, "INTERVAL_S", 0.0)  # would print a line per frame
    src = kitti_tree(tmp_path / "k", {"000000": [car(5, 5, 50, 50)]})
    r = run("convert", "kitti", src, tmp_path / "o", "--workers", 1, "--quiet")
    assert r.exit_code == 0 and "object/s" not in r.output
    assert r.output.splitlines() == [f"kitti: 1 sample (train: 1 sample in 1 shard) -> {tmp_path / 'o'}, version 1 (create)",
                                     "rejected: 0 objects, 0 files; out of range: 0 samples"]
    r = run("synth", "sav", tmp_path / "s", "--frames", 2, "--size", "160x90", "-q")
    assert r.exit_code == 0 and "frame/s" not in r.output and r.output.startswith("sav: 2 frames")


def _commands(cmd, path=()):
    cmd = cmd.loaded() if hasattr(cmd, "loaded") else cmd  # a deferred command (cli.DEFERRED): its module's
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _commands(sub, (*path, name))


def test_every_commands_help_reads_at_80_columns():
    from click.testing import CliRunner as ClickRunner

    from monobev_data.pipeline.cli import SHORT_HELP, command

    cmd = command()
    seen = 0
    for path, sub in _commands(cmd):
        r = ClickRunner().invoke(cmd, [*path, "-h"], terminal_width=80, prog_name="monobev-data")
        assert r.exit_code == 0, (path, r.output)
        lines = r.output.splitlines()
        assert lines[0].startswith(f"Usage: monobev-data {' '.join(path)}".rstrip()), lines[0]
        for ln in lines:
            assert len(ln) <= 80, (path, ln)
            assert "…" not in ln and not re.search(r"<(str|bool|int|float|list|path)", ln), (path, ln)
            assert not re.search(r"\{\w+\}", ln), (path, ln)  # arguments are SRC, not {src}
            assert not ln.rstrip().endswith("...") or ln.startswith("Usage:"), (path, ln)  # no cut short help
        if path:
            assert " ".join(path) in SHORT_HELP, path
        seen += 1
    assert seen >= 20
    usage = ClickRunner().invoke(cmd, ["convert", "kitti", "-h"], terminal_width=80).output
    assert "[OPTIONS] SRC OUT" in usage and "--shard-size N " in usage and "--on-error [fail|skip]" in usage
