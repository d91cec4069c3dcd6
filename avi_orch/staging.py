"""``execute_staged``: a job of a store on an object store (an fsspec URL), run in a local staging
folder: its inputs fetched, its payloads uploaded."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import tempfile
import time
import traceback
from pathlib import Path

from avi_orch.stages import JobResult, JobSpec, execute
from avi_orch.store import PRUNED, ArtifactRef
from avi_orch.store.payloads import payload_path


def execute_staged(spec: JobSpec, url: str) -> JobResult:
    """A job of a remote store (an object store URL), in any worker: its inputs are fetched into a
    local scratch folder, the job runs there as on a local store (``execute``), and its payloads are
    uploaded under their final paths. Only keys and metadata go back to the coordinator, which
    verifies the uploaded objects before it commits them.

    The scratch is the coordinator's own catalog folder when this worker is on its machine (then the
    coordinator sees the job's progress and within-job checkpoints), else a folder in the temporary
    directory; a job's files live in ``staging/<pid>.<ns>`` there, with ``checkpoints`` and
    ``progress`` shared by the jobs of that machine."""
    from avi_orch.store.objects import open_objects

    start = time.time()
    base = Path(spec.root)
    if not (base.is_dir() and os.access(base, os.W_OK)):
        base = Path(tempfile.gettempdir()) / f"avi-orch-{os.getuid()}" / hashlib.sha256(url.encode()).hexdigest()[:16]
    staging = base / "staging"
    work = staging / f"{os.getpid()}.{time.monotonic_ns()}"
    try:
        _clean_staging(staging)
        for sub in ("checkpoints", "progress"):
            (base / sub).mkdir(parents=True, exist_ok=True)
        (work / "tmp").mkdir(parents=True)
        for sub in ("checkpoints", "progress"):
            (work / sub).symlink_to(base / sub, target_is_directory=True)
        objects = open_objects(url)
        for ref in input_refs(spec):
            if ref.format != PRUNED:
                objects.get_file(ref.path, payload_path(work, ref))
        result = execute(dataclasses.replace(spec, root=str(work)))
        if result.ref is not None:
            for ref in (*result.companions, result.ref):  # straight to their final paths; the catalog commits
                objects.put_file(payload_path(work, ref), ref.path)
        return result
    except Exception:
        return JobResult(spec.key, None, {}, os.getpid(), start, time.time(), traceback.format_exc())
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _clean_staging(staging: Path) -> None:
    """Remove the scratch of jobs whose worker died (its pid is in the name)."""
    for leftover in staging.glob("*.*") if staging.is_dir() else []:
        try:
            os.kill(int(leftover.name.split(".")[0]), 0)
        except ProcessLookupError:
            shutil.rmtree(leftover, ignore_errors=True)
        except (ValueError, PermissionError):
            pass


def input_refs(spec: JobSpec) -> list[ArtifactRef]:
    return [ref for value in spec.inputs.values() for ref in (value if isinstance(value, list) else [value])
            if ref is not None]
