"""`--help` is read in a terminal: each option's help is one line of at most 100 characters, as the
scripts print it; the detail goes to the docs pages.

The help of an option is what tyro prints after or under its flags, less tyro's own "(default: ...)";
it must fit on one line at a terminal width of 200 (a docstring of two lines, or one that wraps,
prints on two)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_HELP = 100
COLUMNS = 200

# tyro's appended default, e.g. "(default: 0.0001)", "(default: None)"
TYRO_DEFAULT = re.compile(r"\s*\(default: [^()]*(?:\([^()]*\)[^()]*)*\)$")
FLAG_LINE = re.compile(r"^(-[-\w, ]*?(?: [A-Z{][^ ]*)?)(?:\s{2,}(.*))?$")


def option_help(text: str) -> dict[str, list[str]]:
    """flags -> the lines of their help, from tyro's boxed `--help` output."""
    options, current = {}, None
    for raw in text.splitlines():
        line = raw.strip().strip("│").rstrip()
        if not line.strip() or line.lstrip().startswith(("╭", "╰")):
            continue
        body = line.strip()
        if re.match(r"^ ?-", line):  # flags start at the box's edge; a help line starting "--" is indented
            match = FLAG_LINE.match(body)
            flags, rest = (match.group(1), match.group(2)) if match else (body, None)
            current = flags.strip()
            options[current] = [rest.strip()] if rest else []
        elif current is not None:
            options[current].append(body)
    return options


def problems(text: str) -> list[str]:
    """Each option whose help is not one line of at most MAX_HELP characters (tyro's default left out)."""
    found = []
    for flags, lines in option_help(text).items():
        if flags.startswith("-h"):
            continue
        if len(lines) != 1:
            found.append(f"{flags}: {len(lines)} lines: {' / '.join(lines)}")
            continue
        help_text = TYRO_DEFAULT.sub("", lines[0])
        if len(help_text) > MAX_HELP:
            found.append(f"{flags}: {len(help_text)} characters: {help_text}")
    return found


def test_the_parser_reads_one_line_two_lines_and_long_help():
    text = (
        "╭─ options ─────────────────────────────────────╮\n"
        "│ -h, --help  show this help message and exit   │\n"
        "│ --runs STR  root folder (default: runs)       │\n"
        "│ --expected-seeds INT                          │\n"
        "│             seeds a cell has (default: 5)     │\n"
        "│ --curves, --no-curves                         │\n"
        "│             draw the PNGs; this help goes on  │\n"
        "│             --on a second line (default: True)│\n"
        f"│ --algos {{None}}|{{[STR [STR ...]]}}             │\n"
        f"│             {'x' * 101} (default: None) │\n"
        "╰───────────────────────────────────────────────╯\n"
    )
    assert option_help(text) == {
        "-h, --help": ["show this help message and exit"],
        "--runs STR": ["root folder (default: runs)"],
        "--expected-seeds INT": ["seeds a cell has (default: 5)"],
        "--curves, --no-curves": ["draw the PNGs; this help goes on", "--on a second line (default: True)"],
        "--algos {None}|{[STR [STR ...]]}": ["x" * 101 + " (default: None)"],
    }
    assert [p.split(":")[0] for p in problems(text)] == ["--curves, --no-curves", "--algos {None}|{[STR [STR ...]]}"]


# bc and report.py in the fast tier (test_flag_tables.py holds every script's docstrings to one line there), all six
# in the full suite
@pytest.mark.parametrize(
    "script",
    ["algos/bc.py", "report.py"]
    + [pytest.param(f"algos/{a}.py", marks=pytest.mark.slow) for a in ("fbc", "cql", "dt", "fdt")],
)
def test_each_option_has_one_line_of_help(script):
    env = {**os.environ, "COLUMNS": str(COLUMNS), "PYTHONPATH": str(ROOT)}
    shown = subprocess.run([sys.executable, script, "--help"], cwd=ROOT, env=env, capture_output=True, text=True)
    assert shown.returncode == 0, shown.stderr
    assert len(option_help(shown.stdout)) > 3, f"no options read from {script} --help:\n{shown.stdout}"
    assert problems(shown.stdout) == []
