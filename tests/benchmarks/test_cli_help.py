"""The command line's help: every option of the owned subcommands explained, usage lines, the algorithms."""

from __future__ import annotations

import re

import pytest

from benchmarks.cli import COMMANDS, main


def _help(capsys, *args: str) -> str:
    try:
        code = main([*args, "--help"])
    except SystemExit as exit_:  # the top-level parser's own --help
        code = exit_.code
    assert code == 0
    return capsys.readouterr().out


def _options_without_help(text: str) -> list[str]:
    """The options of an argparse help text whose entry has no explanation."""
    lines = text[text.index("options:") :].splitlines()[1:]
    missing = []
    for i, line in enumerate(lines):
        match = re.match(r"^  (-[-\w]+)(.*)$", line)
        if not match:
            continue
        on_line = re.search(r"\s{2,}\S", match.group(2))  # two spaces after the flag (and metavar), then help
        below = i + 1 < len(lines) and re.match(r"^ {20,}\S", lines[i + 1])
        if not (on_line or below):
            missing.append(match.group(1))
    return missing


@pytest.mark.parametrize("command", ["compare", "bench", "speed"])
def test_every_option_has_help_and_the_usage_names_the_command(capsys, command) -> None:
    text = _help(capsys, command)
    assert text.startswith(f"usage: etmpc {command} ")
    assert _options_without_help(text) == []


def test_the_check_finds_an_option_without_help() -> None:
    text = "options:\n  -h, --help  show this\n  --steps STEPS\n  --quick     one seed\n"
    assert _options_without_help(text) == ["--steps"]


def test_compare_offers_the_tightenings(capsys) -> None:
    text = _help(capsys, "compare")
    assert "--tightening {lipschitz,feedback,auto}" in text
    assert main(["compare", "--quick", "--tightening", "tube", "--out", "unused"]) == 2
    assert "invalid choice: 'tube'" in capsys.readouterr().err


def test_the_top_level_help_lists_the_trainable_algorithms(capsys) -> None:
    from benchmarks.train_trigger import ALGORITHM_NAMES

    text = _help(capsys)
    summary = COMMANDS["train"][1]
    for name in ALGORITHM_NAMES:
        assert name.upper() in summary and name.upper() in text
    assert "etmpc-bench-v1" in text
