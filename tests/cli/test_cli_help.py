"""The ``mocapd`` command line's help: plain text in every command, and the options' one spelling each (the former
spellings still work, unseen)."""

from __future__ import annotations

import argparse
import re

import pytest

from mocapd.daemon.cli import main as cli

REST = re.compile(r"`|:[a-z]+:`|^\s*\.\. [a-z-]+::", re.MULTILINE)
"""reST in a help text: any backquote (literals, roles, references) or a directive."""


def commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command of ``parser``, nested ones included, as the words that name it (``()`` for ``mocapd`` itself)."""
    found = [path]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += commands(sub, (*path, name))
    return found


COMMANDS = commands(cli.parser())


def help_text(capsys, *words: str) -> str:
    """What ``mocapd WORDS --help`` prints, through the real entry point."""
    with pytest.raises(SystemExit) as exited:
        cli.main([*words, "--help"])
    assert exited.value.code == 0
    return capsys.readouterr().out


def test_every_command_is_found():
    assert {("run",), ("calibrate", "dlt"), ("calibrate", "import"), ("calibrate", "charuco")} <= set(COMMANDS)
    assert {("calibrate", "wand"), ("kinematics",), ("reconstruct",), ("export",), ("check-config",)} <= set(COMMANDS)


@pytest.mark.parametrize("words", COMMANDS, ids=lambda words: " ".join(words) or "mocapd")
def test_help_is_plain_text(capsys, words):
    text = help_text(capsys, *words)
    assert text.startswith("usage: mocapd")
    assert not REST.findall(text), f"reST in `mocapd {' '.join(words)} --help`: {REST.findall(text)}"


def test_the_check_finds_rest():
    for marked in ("the ``--config`` file", "see :mod:`mocapd.daemon`", ":func:`run`", "\n.. note::\n"):
        assert REST.search(marked)
    assert not REST.search("--rate-hz HZ: the trigger rate (docs/daemon.md); it's 200 Hz: the default")


RENAMED = [
    (("run",), "--rate-hz", "--rate"),
    (("reconstruct",), "--c3d", "--out"),
    (("kinematics",), "--csv", "--out"),
]
"""Each renamed option: the command, its spelling, and its former one."""


@pytest.mark.parametrize(("words", "new", "old"), RENAMED)
def test_former_spellings_are_not_shown(capsys, words, new, old):
    text = help_text(capsys, *words)
    assert re.search(rf"{new}\b", text) and not re.search(rf"{old}(?![\w-])", text)


def parse(*argv: str) -> argparse.Namespace:
    return cli.parser().parse_args(list(argv))


def test_run_rate_hz_and_its_former_spelling():
    assert parse("run", "--sim", "--rate-hz", "100").rate_hz == 100.0
    assert parse("run", "--sim", "--rate", "50").rate_hz == 50.0
    assert parse("run", "--sim").rate_hz is None


RECONSTRUCT = ["reconstruct", "--calibration", "c", "--centroids", "p", "--markerset", "m", "--static", "1-2"]
KINEMATICS = ["kinematics", "--markerset", "m", "--static", "1-2", "--trial", "walk1"]


def test_reconstruct_outputs_and_the_former_spelling():
    both = parse(*RECONSTRUCT, "--c3d", "a.c3d", "--trc", "a.trc")
    assert (both.c3d, both.trc) == ("a.c3d", "a.trc")
    former = parse(*RECONSTRUCT, "--out", "b.trc")
    assert (former.c3d, former.trc) == ("b.trc", None)  # written by its suffix, as before


def test_kinematics_csv_and_the_former_spelling():
    assert parse(*KINEMATICS, "--csv", "a.csv").csv == "a.csv"
    assert parse(*KINEMATICS, "--out", "b.csv").csv == "b.csv"


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (KINEMATICS, "one of the arguments --csv is required"),
        ([*KINEMATICS, "--csv", "a.csv", "--out", "b.csv"], "not allowed with argument"),
        (["run", "--sim", "--rate-hz", "1", "--rate", "2"], "not allowed with argument"),
    ],
)
def test_a_spelling_and_its_former_one_are_one_option(capsys, argv, error):
    with pytest.raises(SystemExit) as exited:
        parse(*argv)
    assert exited.value.code == 2 and error in capsys.readouterr().err


def test_reconstruct_needs_an_output(capsys):
    assert cli.main(RECONSTRUCT) == 1
    assert "name at least one output: --c3d or --trc" in capsys.readouterr().err
