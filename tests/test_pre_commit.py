"""`.pre-commit-config.yaml` runs what CI checks first (ruff check, ruff format, the five bookkeeping blocks), with
local hooks only: each a tool of the project's environment, so that `pre-commit run` downloads nothing."""

from __future__ import annotations

import importlib.util
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / ".pre-commit-config.yaml"
PRE_COMMIT = "pre-commit==4.7.0"  # where this environment has none (it is not in the dev extras)


def hooks() -> list[dict]:
    return [hook for repo in yaml.safe_load(CONFIG.read_text())["repos"] for hook in repo["hooks"]]


def test_every_hook_is_local_and_runs_a_command_of_this_environment():
    repos = yaml.safe_load(CONFIG.read_text())["repos"]
    assert [repo["repo"] for repo in repos] == ["local"]  # a repo's URL is a clone: a download
    assert [hook["id"] for hook in hooks()] == ["ruff-check", "ruff-format", "bookkeeping-blocks"]
    for hook in hooks():
        assert hook["language"] == "system", hook  # any other language builds an environment: a download
        tool, *args = shlex.split(hook["entry"])
        assert shutil.which(tool, path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"), tool
        if tool == "python":
            assert (ROOT / args[0]).is_file(), args[0]


@pytest.mark.slow  # a clone, and pre-commit installed where this environment has none
def test_pre_commit_run_passes_offline_and_fails_on_a_changed_block(tmp_path):
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: pre-commit runs on a repository's files")
    if importlib.util.find_spec("pre_commit"):
        pre_commit = [sys.executable, "-m", "pre_commit"]
    else:
        subprocess.run([sys.executable, "-m", "venv", tmp_path / "venv"], check=True)
        pip = [tmp_path / "venv" / "bin" / "pip", "install", "-q", PRE_COMMIT]
        subprocess.run(pip, check=True, capture_output=True, timeout=600)
        pre_commit = [str(tmp_path / "venv" / "bin" / "pre-commit")]
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", ROOT, clone], check=True)
    shutil.copy(CONFIG, clone / CONFIG.name)  # the config as it is here, committed or not
    subprocess.run(["git", "add", CONFIG.name], cwd=clone, check=True)
    home = tmp_path / "pre-commit-home"
    nowhere = "http://127.0.0.1:9"  # the discard port: a download would be refused
    env = os.environ | {"PRE_COMMIT_HOME": str(home)}
    env |= {name: nowhere for name in ("http_proxy", "https_proxy", "HTTP_PROXY", "HTTPS_PROXY")}

    def run() -> subprocess.CompletedProcess:
        command = [*pre_commit, "run", "--all-files"]
        return subprocess.run(command, cwd=clone, env=env, capture_output=True, text=True, timeout=600)

    done = run()
    assert done.returncode == 0, done.stdout + done.stderr
    assert [p.name for p in home.iterdir() if p.is_dir()] == []  # no hook repository was cloned
    cql = clone / "algos" / "cql.py"
    cql.write_text(cql.read_text() + "# one more line\n")
    refused = run()
    assert refused.returncode == 1
    assert "the bookkeeping block of cql.py differs" in refused.stdout, refused.stdout
