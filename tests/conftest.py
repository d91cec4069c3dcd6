import logging
import os
import shutil
import signal
import subprocess
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock

ROOT = Path(__file__).resolve().parents[1]
JOBS = ROOT / "jobs"
TINY = JOBS / "four_rooms_tiny.toml"

os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker per core, at most 4 (each imports torch and MuJoCo, and many tests start
    their own pool of two)."""
    return max(1, min(4, len(os.sched_getaffinity(0))))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files with fault tests first: they are the long ones, and the workers take files in this
    order (``--dist loadfile``), so the short files fill in behind them rather than trail at the end."""
    faulty = {item.path for item in items if item.get_closest_marker("fault")}
    items.sort(key=lambda item: item.path not in faulty)


def cli(*args) -> list[str]:
    return [sys.executable, "-m", "avi_orch.cli", *map(str, args)]


# Options whose command needs a process of its own: an S3 store (fsspec caches listings per process)
# and Dask (a client per process).
OWN_PROCESS = ("--dask", "--dask-local", "s3://")


def run_cli(*args, timeout: float | None = None, **kw) -> subprocess.CompletedProcess[str]:
    """``avi-orch *args``, as a finished process. In this process (click's runner), which spares each
    call the interpreter's start and the imports (about 1 s of CPU, most of a one-line error's cost),
    unless the call needs a process of its own: ``env``, ``cwd`` or a ``timeout`` given, an S3 store or
    Dask, or ``AVI_ORCH_TEST_SUBPROCESS=1`` (then every call is a real ``avi-orch`` process)."""
    argv = [str(a) for a in args]
    if kw or timeout is not None or os.environ.get("AVI_ORCH_TEST_SUBPROCESS") == "1" \
            or any(a.startswith(OWN_PROCESS) for a in argv):
        return subprocess.run(cli(*argv), capture_output=True, text=True, timeout=timeout or 300, **kw)
    return invoke(argv)


def invoke(argv: list[str]) -> subprocess.CompletedProcess[str]:
    """The CLI's ``main`` on ``argv`` in this process, with what a process of its own would give: the
    log's warnings on stderr, a traceback there if it raised, and the signal handlers as they were."""
    from click.testing import CliRunner

    from avi_orch.cli import main
    from avi_orch.progress import StderrHandler

    root, handler = logging.getLogger(), StderrHandler()
    level, handlers = root.level, {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if {"-v", "--verbose"} & set(argv) else logging.WARNING)
    try:
        result = CliRunner().invoke(main, argv, prog_name="avi-orch")
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        for sig, was in handlers.items():
            signal.signal(sig, was)
    stderr = result.stderr
    if result.exc_info is not None and not isinstance(result.exc_info[1], SystemExit):
        stderr += "".join(traceback.format_exception(*result.exc_info))
    return subprocess.CompletedProcess(cli(*argv), result.exit_code, result.stdout, stderr)


def made_once(factory: pytest.TempPathFactory, name: str, make: Callable[[Path], None]) -> Path:
    """A folder made by ``make`` once per test session, however many xdist workers ask for it: the
    first makes it under a lock in the session's shared temporary folder, the others wait and reuse
    it. Tests read it, or copy it before they change anything."""
    base = factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the workers' folders share this parent
    folder = base / name
    with FileLock(f"{folder}.lock"):
        if not (folder / ".made").is_file():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            make(folder)
            (folder / ".made").touch()
    return folder


def _run_tiny(folder: Path, rounds: int, run: str) -> None:
    task = folder / "tiny.toml"
    text = TINY.read_text()
    assert "rounds = 3\n" in text
    task.write_text(text.replace("rounds = 3\n", f"rounds = {rounds}\n", 1))
    out = run_cli("run", task, "--store", folder / "s", "--name", run, "--workers", "2")
    assert out.returncode == 0, out.stderr


@pytest.fixture(scope="session")
def tiny_reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The store of one uninterrupted run of the tiny task (3 rounds, run ``ref``, a pool of two): what the
    fault tests (kill -9, Dask, S3) compare their tables with. Read only."""
    return made_once(tmp_path_factory, "tiny-reference", lambda f: _run_tiny(f, 3, "ref")) / "s"


@pytest.fixture(scope="session")
def tiny_finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A finished two-round run of the tiny task (run ``r``, a pool of two): its store and its task file.
    Read only: copy the store before changing it."""
    folder = made_once(tmp_path_factory, "tiny-finished", lambda f: _run_tiny(f, 2, "r"))
    return folder / "s", folder / "tiny.toml"


@pytest.fixture
def tiny_task_text() -> str:
    return (JOBS / "four_rooms_tiny.toml").read_text()


def derived_task(preset: str, overrides: list[str]) -> str:
    """A shipped task file with ``key=value`` overrides applied, as TOML text (tiny budgets for tests)."""
    import tomllib

    import tomli_w

    from avi_orch.task import apply_overrides

    return tomli_w.dumps(apply_overrides(tomllib.loads((JOBS / preset).read_text()), overrides))


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3_env(tmp_path_factory):
    """A real S3 API on loopback (moto's server, in a thread of this process), reached through s3fs. The
    variables are set here and returned for subprocesses (the CLI, Dask workers)."""
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "XDG_CACHE_HOME": str(tmp_path_factory.mktemp("cache"))}  # default catalog folders: not the user's
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield env
    finally:
        server.stop()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def bucket(s3_env, request):
    """A new, empty bucket; its name."""
    import re
    import uuid

    import s3fs

    name = re.sub(r"[^a-z0-9-]", "-", request.node.name.lower())[:40].strip("-") + "-" + uuid.uuid4().hex[:8]
    s3fs.S3FileSystem(skip_instance_cache=True).mkdir(name)
    return name
