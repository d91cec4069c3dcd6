import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
JOBS = ROOT / "jobs"

os.environ.setdefault("OMP_NUM_THREADS", "1")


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
