"""The shape of the five algorithm files: the method first, then one bookkeeping block, byte-identical in all five.

A reader of algos/<algo>.py meets the docstring, Args, the networks, the loss or update, `evaluate` and `main` (the
data, the model, the optimizer, the training loop) before the banner; everything after the banner is the same
file-independent run bookkeeping in every script.

A change to the block is made in one file; this copies it into the other four (and refuses, naming them, where two
or more copies changed differently), and `--check` only says whether the five agree:

    python tests/test_layout.py --write
"""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ALGOS = Path(__file__).resolve().parents[1] / "algos"
SCRIPTS = ("bc", "fbc", "cql", "dt", "fdt")
BANNER = "# " + "=" * 117 + "\n# Run bookkeeping:"
PAIRS = {"fbc": "bc", "fdt": "dt"}  # a filtered variant: its pair's limits plus the filter's lines
# the method part's length, the training loop's first line and main's length, at most
LIMITS = {"bc": (240, 200, 120), "cql": (480, 420, 120), "dt": (485, 430, 120)}
# the block is what does not depend on the algorithm (docs/development.md#the-layout-of-an-algorithm-file)
BLOCK_LINES = 637


def split(source: str) -> tuple[str, str]:
    """(method part, bookkeeping block) of an algorithm file's text: before the banner, and from it to the end."""
    assert source.count(BANNER) == 1, "one bookkeeping banner"
    at = source.index(BANNER)
    return source[:at], source[at:]


def differing_copies(blocks: dict) -> list:
    """The scripts whose block is not byte-identical to bc.py's."""
    return [name for name, block in blocks.items() if block != blocks["bc"]]


class BlockConflict(Exception):
    """The copies of the block cannot be made one by copying: which copy changed is not clear."""


def sync_blocks(folder: Path) -> tuple:
    """Copy the changed block into the other files of `folder` (the five scripts); return the script it came from
    and the scripts written (none where the five agree).

    The copies left alone agree, so the copy that changed is the one the majority does not hold: 4 equal and 1
    other, or 3 equal and 2 others equal to each other (one change copied by hand into two files). Two copies that
    differ from the three and from each other, or no three that agree, raise `BlockConflict` naming them."""
    sources = {name: (folder / f"{name}.py").read_text() for name in SCRIPTS}
    for name, source in sources.items():
        if source.count(BANNER) != 1:
            raise BlockConflict(f"{name}.py has {source.count(BANNER)} bookkeeping banners, one is needed")
    holders = {}  # block -> the scripts that hold it
    for name, source in sources.items():
        holders.setdefault(split(source)[1], []).append(name)
    if len(holders) == 1:
        return None, []
    unchanged = max(holders.values(), key=len)
    changed = [names for names in holders.values() if names is not unchanged]
    again = "make it one change in one file and run `python tests/test_layout.py --write` again"
    if len(unchanged) < 3:
        groups = " | ".join(", ".join(f"{n}.py" for n in names) for names in holders.values())
        raise BlockConflict(f"no three copies of the bookkeeping block agree ({groups}): {again}")
    if len(changed) > 1:
        culprits = " and ".join(", ".join(f"{n}.py" for n in names) for names in changed)
        raise BlockConflict(f"{culprits} changed the bookkeeping block differently: {again}")
    block = split(sources[changed[0][0]])[1]
    for name in unchanged:
        (folder / f"{name}.py").write_text(split(sources[name])[0] + block)
    return changed[0][0], unchanged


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
    assert differing_copies(blocks) == [], "`python tests/test_layout.py --write` copies the changed one to the rest"


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_one_byte_change_in_one_copy_is_found(name):
    blocks = {n: split(read(n))[1] for n in SCRIPTS}
    at = len(blocks[name]) // 2
    changed = blocks[name][:at] + chr(ord(blocks[name][at]) ^ 1) + blocks[name][at + 1 :]
    blocks[name] = changed
    assert differing_copies(blocks) == ([name] if name != "bc" else [n for n in SCRIPTS if n != "bc"])


def copy_of_the_scripts(folder: Path) -> Path:
    """The five scripts, each with bc.py's block (the tree's copies may be mid-change), and this file, in `folder`:
    `python tests/test_layout.py` run there works on the copies."""
    (folder / "algos").mkdir()
    (folder / "tests").mkdir()
    block = split(read("bc"))[1]
    for name in SCRIPTS:
        (folder / "algos" / f"{name}.py").write_text(split(read(name))[0] + block)
    shutil.copy(__file__, folder / "tests")
    return folder


def change_block(folder: Path, name: str, line: str) -> None:
    """Insert `line` into the middle of the block of `folder`'s algos/<name>.py, at a line's start."""
    path = folder / "algos" / f"{name}.py"
    method, block = split(path.read_text())
    at = block.index("\n", len(block) // 2) + 1
    path.write_text(method + block[:at] + line + block[at:])


def blocks_in(folder: Path) -> dict:
    return {name: split((folder / "algos" / f"{name}.py").read_text()) for name in SCRIPTS}


@pytest.mark.parametrize("changed", [("cql",), ("bc",), ("fbc", "fdt")], ids=["one", "bc", "two the same"])
def test_write_copies_the_changed_block_into_the_others(tmp_path, changed):
    folder = copy_of_the_scripts(tmp_path)
    methods = {name: parts[0] for name, parts in blocks_in(folder).items()}
    for name in changed:
        change_block(folder, name, "# a new line\n")
    source, written = sync_blocks(folder / "algos")
    assert source == changed[0] and written == [name for name in SCRIPTS if name not in changed]
    after = blocks_in(folder)
    assert {parts[0] for parts in after.values()} == set(methods.values())  # each file keeps its method
    assert all(after[name][0] == methods[name] for name in SCRIPTS)
    assert {parts[1] for parts in after.values()} == {after[changed[0]][1]}
    assert "\n# a new line\n" in after["bc"][1]
    assert sync_blocks(folder / "algos") == (None, [])


@pytest.mark.parametrize(
    "changes",
    [{"cql": "# one\n", "dt": "# two\n"}, {"bc": "# one\n", "fbc": "# one\n", "cql": "# two\n", "dt": "# two\n"}],
    ids=["two differently", "no three agree"],
)
def test_write_refuses_copies_changed_differently(tmp_path, changes):
    folder = copy_of_the_scripts(tmp_path)
    for name, line in changes.items():
        change_block(folder, name, line)
    before = {path: path.read_text() for path in (folder / "algos").iterdir()}
    with pytest.raises(BlockConflict) as refused:
        sync_blocks(folder / "algos")
    assert all(f"{name}.py" in str(refused.value) for name in changes)
    assert {path: path.read_text() for path in (folder / "algos").iterdir()} == before


def test_the_command_writes_or_refuses_in_one_line(tmp_path):
    """`python tests/test_layout.py --write` as a maintainer runs it, on copies: one changed copy is written to the
    rest; then two copies changed differently are refused with one `error:` line naming them, exit status 1."""
    folder = copy_of_the_scripts(tmp_path)
    change_block(folder, "dt", "# a new line\n")
    command = [sys.executable, "tests/test_layout.py", "--write"]
    done = subprocess.run(command, cwd=folder, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "wrote algos/bc.py (the block of algos/dt.py)" in done.stdout
    assert len({parts[1] for parts in blocks_in(folder).values()}) == 1
    change_block(folder, "bc", "# one\n")
    change_block(folder, "fdt", "# two\n")
    refused = subprocess.run(command, cwd=folder, capture_output=True, text=True)
    assert refused.returncode == 1 and refused.stdout == ""
    assert refused.stderr.count("\n") == 1 and refused.stderr.startswith("error: bc.py and fdt.py changed")
    check = subprocess.run([sys.executable, "tests/test_layout.py", "--check"], cwd=folder, capture_output=True)
    assert check.returncode == 1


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


if __name__ == "__main__":
    assert sys.argv[1:] in (["--write"], ["--check"]), __doc__
    try:
        if sys.argv[1] == "--check":
            differ = differing_copies({name: split(read(name))[1] for name in SCRIPTS})
            if differ:
                names = ", ".join(f"{n}.py" for n in differ)
                fix = "`python tests/test_layout.py --write` copies a changed one to the rest"
                raise BlockConflict(f"the bookkeeping block of {names} differs from bc.py's: {fix}")
        else:
            source, written = sync_blocks(ALGOS)
            for name in written:
                print(f"wrote algos/{name}.py (the block of algos/{source}.py)")
            print("the five blocks agree")
    except BlockConflict as err:
        sys.exit(f"error: {err}")
