"""The shape of the five algorithm files: the method first, then one bookkeeping block, byte-identical in all five.

A reader of algos/<algo>.py meets the docstring, Args, the networks, the loss or update, `evaluate` and `main` (the
data, the model, the optimizer, the training loop) before the banner; everything after the banner is the same
file-independent run bookkeeping in every script.
"""

import re
from pathlib import Path

import pytest

ALGOS = Path(__file__).resolve().parents[1] / "algos"
SCRIPTS = ("bc", "fbc", "cql", "dt", "fdt")
BANNER = "# " + "=" * 117 + "\n# Run bookkeeping:"
PAIRS = {"fbc": "bc", "fdt": "dt"}  # a filtered variant: its pair's limits plus the filter's lines
# the method part's length, the training loop's first line and main's length, at most
LIMITS = {"bc": (240, 200, 120), "cql": (480, 420, 120), "dt": (485, 430, 120)}
# the block is what does not depend on the algorithm (docs/development.md#the-layout-of-an-algorithm-file)
BLOCK_LINES = 515


def split(source: str) -> tuple[str, str]:
    """(method part, bookkeeping block) of an algorithm file's text: before the banner, and from it to the end."""
    assert source.count(BANNER) == 1, "one bookkeeping banner"
    at = source.index(BANNER)
    return source[:at], source[at:]


def differing_copies(blocks: dict) -> list:
    """The scripts whose block is not byte-identical to bc.py's."""
    return [name for name, block in blocks.items() if block != blocks["bc"]]


def measure(source: str) -> dict:
    method, block = split(source)
    lines = source.splitlines()
    loop = next(i for i, line in enumerate(lines, 1) if re.match(r"    for epoch in range\(", line))
    main = next(i for i, line in enumerate(lines, 1) if line.startswith("def main("))
    main_end = next(i for i in range(main, len(lines)) if lines[i] and not lines[i].startswith((" ", ")")))
    return {
        "lines": len(lines),
        "method": method.count("\n"),
        "loop": loop,
        "main": len("\n".join(lines[main - 1 : main_end]).rstrip().splitlines()),
        "block": block.count("\n"),
    }


def read(name: str) -> str:
    return (ALGOS / f"{name}.py").read_text()


def filter_lines(name: str) -> int:
    """The lines `diff algos/<pair>.py algos/<name>.py` adds: how much a variant may exceed its pair."""
    return max(0, read(name).count("\n") - read(PAIRS[name]).count("\n"))


def test_the_bookkeeping_block_is_byte_identical_in_all_five():
    blocks = {name: split(read(name))[1] for name in SCRIPTS}
    assert differing_copies(blocks) == []


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_one_byte_change_in_one_copy_is_found(name):
    blocks = {n: split(read(n))[1] for n in SCRIPTS}
    at = len(blocks[name]) // 2
    changed = blocks[name][:at] + chr(ord(blocks[name][at]) ^ 1) + blocks[name][at + 1 :]
    blocks[name] = changed
    assert differing_copies(blocks) == ([name] if name != "bc" else [n for n in SCRIPTS if n != "bc"])


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_method_comes_first_within_its_limits(name):
    sizes = measure(read(name))
    print(f"{name}.py: {sizes}")  # pytest -s shows the numbers
    method_max, loop_max, main_max = LIMITS[PAIRS.get(name, name)]
    extra = filter_lines(name) if name in PAIRS else 0
    assert sizes["method"] <= method_max + extra
    assert sizes["loop"] <= loop_max + extra
    assert sizes["main"] <= main_max
    assert sizes["block"] <= BLOCK_LINES


BOOKKEEPING = ("def save_atomic", "def load_plain", "def save_policy", "def load_policy", "def resolve_device",
               "def resume_device", "def hardware_name", "def evaluate_policy_file", "class Run", "class Stopped",
               'if __name__ == "__main__"')  # fmt: skip


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_block_holds_the_bookkeeping_and_the_method_part_none_of_it(name):
    method, block = split(read(name))
    for definition in BOOKKEEPING:
        assert f"\n{definition}" in block and f"\n{definition}" not in method
