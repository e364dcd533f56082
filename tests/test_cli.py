"""The command-line dispatcher: known commands, clear errors."""
import subprocess
import sys

import pytest

from hmlib.cli import BENCHES, COMMANDS, build_parser


def test_every_command_is_listed_in_help():
    text = build_parser([]).format_help()
    for name in COMMANDS:
        assert name in text
    assert "bench" in text


def test_unknown_command_fails():
    with pytest.raises(SystemExit) as exc:
        build_parser(["nope"]).parse_args(["nope"])
    assert exc.value.code == 2


@pytest.mark.parametrize("name", sorted(BENCHES))
def test_bench_subcommands_parse_help(name):
    out = subprocess.run([sys.executable, "-m", "hmlib", "bench", name, "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout
