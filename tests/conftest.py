"""Shared fixtures: tiny real datasets in both layouts, and a local HTTP file server.

- `d4rl_file`: Path of `hopper_tiny.hdf5`, D4RL layout, stepped in gymnasium Hopper-v4
  (17 trajectories ending in terminals or timeouts, then a trailing partial one). Session-scoped.
- `robomimic_file`: Path of `lift_tiny.hdf5`, robomimic v1.5 layout, stepped in robosuite Lift
  (6 demos x 15 steps; demos 1, 3, 4, 5 successful, some with reward back to 0). Session-scoped.
- `robomimic_dense_file`: the same layout and successes, with shaped rewards in [0, 0.5) on the
  other steps (a low_dim_dense file). Session-scoped.
  The three are made once per session, by the first pytest-xdist worker that needs one, and shared (`made_once`).
- `isolated_cache`: D4RL_DATASET_DIR in the test's tmp_path, no environment proxy for 127.0.0.1 and no
  mirror, so that no test touches the user's real cache or a real host (the test_common_*.py files use it on
  every test).
- `http_server`: a real HTTP server on 127.0.0.1 serving `http_server.root` (a fresh folder
  per test), honouring `Range: bytes=N-`; `http_server.mode` switches it to "normal",
  "drop" (announce the full Content-Length, send `drop_after` bytes, close), "stall" (the same,
  but wait 2 s before closing, so a client's read times out), "404", "500" or "ignore_range"
  (always 200 with the whole file), "redirect" (302 to /moved/<path>, served there), "no_length"
  (no Content-Length: the body ends at close), "wrong_range" (a 206 starting at byte 0 whatever
  was asked) or "503"; `http_server.path_modes` gives a path prefix a mode of its own (two hosts on
  one server). Every request is logged in
  `http_server.requests`. The server thread lives for the session; its state is reset per test.

- `no_gpus` (autouse): every test runs as if the machine had no GPU, unless it is marked `gpu`: an empty
  CUDA_VISIBLE_DEVICES, an `nvidia-smi` that finds no GPU first on PATH, and torch (where imported) seeing none.
- `path_without_nvidia_smi`: a PATH on which no `nvidia-smi` is found at all. Session-scoped.

The tools of the environment that runs the tests (ruff, mkdocs, pip, the `python` that benchmark.sh starts) come
first on PATH for the whole session, as in an activated venv: `.venv/bin/python -m pytest` passes without one.

The file builders (`write_d4rl`, `write_robomimic`, ...) live in tests/fixtures.py.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from fixtures import make_hopper_file, make_lift_file


def made_once(tmp_path_factory, folder: str, name: str, make) -> Path:
    """`make(path)` of `folder/name`, made once for the whole session: under xdist the first worker to ask makes
    it in the folder all workers share (the one above their own), the others wait on its lock and read it. A
    robosuite file costs seconds of stepping; each worker making its own would pay them once per worker."""
    import fcntl

    base = tmp_path_factory.getbasetemp()
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return make(tmp_path_factory.mktemp(folder) / name)
    path = base.parent / folder / name
    path.parent.mkdir(exist_ok=True)
    with open(base.parent / f"{folder}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists():
            make(path.with_name(f"{name}.part"))
            path.with_name(f"{name}.part").rename(path)  # whole or absent: a worker that failed leaves no file
    return path


@pytest.fixture(scope="session")
def d4rl_file(tmp_path_factory) -> Path:
    return made_once(tmp_path_factory, "d4rl", "hopper_tiny.hdf5", make_hopper_file)


@pytest.fixture(scope="session")
def robomimic_file(tmp_path_factory) -> Path:
    return made_once(tmp_path_factory, "robomimic", "lift_tiny.hdf5", make_lift_file)


@pytest.fixture(scope="session")
def robomimic_dense_file(tmp_path_factory) -> Path:
    return made_once(
        tmp_path_factory, "robomimic_dense", "lift_dense_tiny.hdf5", lambda path: make_lift_file(path, shaped=True)
    )


# ---------------------------------------------------------------------------------------------
# No GPU, unless a test is about GPUs
# ---------------------------------------------------------------------------------------------

NO_GPU_SMI = "#!/bin/sh\necho 'No devices were found'\nexit 6\n"  # nvidia-smi where the driver finds no GPU


def pytest_configure(config):
    # sys.executable's folder, unresolved: a venv's bin/python is a link to the interpreter it was made from
    os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    config.addinivalue_line("markers", "gpu: about GPUs: sets the GPUs it sees itself (the no_gpus fixture stays out)")


@pytest.fixture(scope="session")
def _no_gpu_bin(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("no_gpu_bin")
    (folder / "nvidia-smi").write_text(NO_GPU_SMI)
    (folder / "nvidia-smi").chmod(0o755)
    return folder


@pytest.fixture(autouse=True)
def no_gpus(request, monkeypatch, _no_gpu_bin):
    """A test not about GPUs sees none, on a GPU machine too: the scripts and benchmark.sh it starts get an empty
    CUDA_VISIBLE_DEVICES and an nvidia-smi that finds no GPU, and torch in this process reports none."""
    if request.node.get_closest_marker("gpu"):
        return
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    monkeypatch.setenv("PATH", f"{_no_gpu_bin}{os.pathsep}{os.environ.get('PATH', '')}")
    torch = sys.modules.get("torch")  # imported by the test modules at collection, if any needs it
    if torch is not None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)


@pytest.fixture(scope="session")
def path_without_nvidia_smi(tmp_path_factory) -> str:
    """PATH less every nvidia-smi: a folder that holds one is replaced by a folder of links to its other files."""
    folders = []
    for folder in os.environ.get("PATH", "").split(os.pathsep):
        if folder and (Path(folder) / "nvidia-smi").exists():
            copy = tmp_path_factory.mktemp("without_nvidia_smi")
            for item in Path(folder).iterdir():
                if item.name != "nvidia-smi":
                    (copy / item.name).symlink_to(item)
            folder = str(copy)
        folders.append(folder)
    return os.pathsep.join(folders)


@pytest.fixture
def isolated_cache(tmp_path, monkeypatch):
    """No test may touch the user's real D4RL cache, go through an environment proxy or reach a real mirror
    (a test that serves mirrors sets common.D4RL_MIRRORS or D4RL_MIRROR to its local server)."""
    import common

    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl_cache"))
    monkeypatch.setattr(common, "D4RL_MIRRORS", ())
    monkeypatch.delenv("D4RL_MIRROR", raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")


# ---------------------------------------------------------------------------------------------
# Local HTTP server
# ---------------------------------------------------------------------------------------------

MODES = ("normal", "drop", "stall", "404", "500", "503", "ignore_range", "redirect", "no_length", "wrong_range")


class _Handler(BaseHTTPRequestHandler):
    server_version = "TestFileServer/1.0"

    def log_message(self, *args):  # keep pytest output clean
        pass

    def do_GET(self):
        state: FileServer = self.server.state
        range_header = self.headers.get("Range")
        path = urllib.parse.urlsplit(self.path).path.lstrip("/")
        mode = next((m for prefix, m in state.path_modes.items() if path.startswith(prefix)), state.mode)
        state.requests.append({"path": self.path, "range": range_header, "mode": mode})
        if mode == "404":
            return self.send_error(404, "Not Found")
        if mode == "500":
            return self.send_error(500, "Internal Server Error")
        if mode == "503":  # a host that is down for maintenance
            return self.send_error(503, "Service Unavailable")
        relative = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path).lstrip("/")
        if mode == "redirect":  # as the Robomimic host does: the file lives at another address
            if not relative.startswith("moved/"):
                self.send_response(302, "Found")
                self.send_header("Location", f"/moved/{relative}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            relative = relative.removeprefix("moved/")
        if state.root is None:
            return self.send_error(404, "Not Found")
        file = (state.root / relative).resolve()
        if not file.is_file() or state.root.resolve() not in file.parents:
            return self.send_error(404, "Not Found")
        data = file.read_bytes()
        size, start, status = len(data), 0, 200
        if range_header and mode != "ignore_range":
            match = re.fullmatch(r"bytes=(\d+)-", range_header.strip())
            if match:
                start = int(match.group(1))
                if start >= size:
                    self.send_response(416, "Range Not Satisfiable")
                    self.send_header("Content-Range", f"bytes */{size}")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                status = 206
        body = data[start:]
        self.send_response(status)
        self.send_header("Content-Type", "application/octet-stream")
        if mode == "no_length":  # the body ends when the connection closes
            self.close_connection = True
        else:
            self.send_header("Content-Length", str(len(body)))
        self.send_header("Accept-Ranges", "none" if mode == "ignore_range" else "bytes")
        if status == 206:
            first = 0 if mode == "wrong_range" else start  # "wrong_range": a range other than the one asked for
            self.send_header("Content-Range", f"bytes {first}-{size - 1}/{size}")
        self.end_headers()
        if mode in ("drop", "stall"):
            body = body[: state.drop_after]
            self.close_connection = True
        try:
            self.wfile.write(body)
            self.wfile.flush()
            if mode == "stall":
                time.sleep(2.0)
        except (BrokenPipeError, ConnectionResetError):
            pass


class FileServer:
    """State of the session's server; tests switch `mode` and read `requests`."""

    def __init__(self):
        self.root: Path | None = None
        self.mode = "normal"
        self.path_modes: dict[str, str] = {}  # path prefix -> its own mode, so one server can be two hosts
        self.drop_after = 0
        self.requests: list[dict] = []
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
        self.httpd.daemon_threads = True
        self.httpd.state = self
        self.port = self.httpd.server_address[1]
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def url(self, relative: str) -> str:
        return f"{self.base_url}/{relative.lstrip('/')}"

    def set_mode(self, mode: str, drop_after: int = 0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        self.mode, self.drop_after = mode, drop_after

    def put(self, relative: str, content: bytes) -> Path:
        """Serve `content` at `/<relative>`."""
        path = self.root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)
        return path

    def reset(self, root: Path) -> None:
        self.root, self.mode, self.drop_after, self.path_modes = Path(root), "normal", 0, {}
        self.requests.clear()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="session")
def _file_server():
    server = FileServer()
    yield server
    server.close()


@pytest.fixture
def http_server(_file_server, tmp_path_factory, monkeypatch) -> FileServer:
    """The session's local server, reset for this test to serve a fresh empty folder."""
    # a proxy from the environment must not intercept requests to the local server
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")
    _file_server.reset(tmp_path_factory.mktemp("served"))
    yield _file_server
    _file_server.reset(_file_server.root)
