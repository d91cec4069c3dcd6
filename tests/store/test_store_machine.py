"""A state machine over store operations (issue 27): jobs that finish or are killed at their worst moment,
renamed run folders, lost refs, a lost catalog, rebuilds, gc and fsck repairs, in any order. Whatever
happens, no payload a run's files reference is ever lost: every repair either keeps it or refuses."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
import tempfile
import time
from pathlib import Path

import pandas as pd
from click.testing import CliRunner
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from avi_orch.cli import main
from avi_orch.store import Store, StoreError, write_payload
from avi_orch.store import fsck as store_fsck
from avi_orch.store import rebuild as store_rebuild
from avi_orch.store.payloads import object_path

RUNS = ("a", "b")
SLOTS = [("train", "e0", 1), ("train", "e1", 1), ("estimate", "", 1), ("train", "e0", 2)]


class StoreMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.root = Path(tempfile.mkdtemp(prefix="avi-orch-machine-")) / "s"
        self.kept: dict[str, str] = {}  # key -> sha256 of every payload some run's files reference
        self.slots: dict[tuple[str, str, str, int], str] = {}  # (run, stage, edge, round) -> its current key
        self.renamed: set[str] = set()
        self.counter = 0

    def teardown(self) -> None:
        shutil.rmtree(self.root.parent, ignore_errors=True)

    def _store(self) -> Store | None:
        try:
            return Store(self.root, create=False)
        except StoreError:  # a lost catalog or a renamed folder: refused, as every command is
            return None

    @initialize()
    def make_runs(self) -> None:
        store = Store(self.root)
        for run in RUNS:
            store.create_run(run, "t", "h" * 16, 0, 'name = "t"\n')
        store.close()

    def _job(self, run: str, slot: int, killed_before_ref: bool) -> None:
        store = self._store()
        if store is None:
            return
        stage, edge, round_ = SLOTS[slot]
        self.counter += 1
        frame = pd.DataFrame({"x": [self.counter, slot]})
        key = hashlib.sha256(f"{run}{slot}{self.counter}".encode()).hexdigest()[:32]
        try:
            ref = write_payload(self.root, stage, key, frame)
            store.commit(ref, [], {}, {"samples": 1})
            now = time.time()
            store.log_job(run, {"run": run, "key": key, "kind": stage, "edge": edge, "round": round_,
                                "status": "done", "attempt": 1, "start": now, "end": now, "seconds": 0.0,
                                "samples": 1, "worker_pid": 1, "error": ""})
            self.kept[key] = ref.sha256  # its job log names it from here on
            self.slots[(run, stage, edge, round_)] = key
            if not killed_before_ref:
                store.add_ref(run, key, stage, edge, round_, 1.0)
        finally:
            store.close()

    @precondition(lambda self: not self.renamed)
    @rule(run=st.sampled_from(RUNS), slot=st.integers(0, len(SLOTS) - 1), killed=st.booleans())
    def job(self, run: str, slot: int, killed: bool) -> None:
        """A job finishes, or its coordinator is killed between the job log and the ref."""
        self._job(run, slot, killed)

    @rule(run=st.sampled_from(RUNS))
    def orphan(self, run: str) -> None:
        """A worker wrote a payload, and its coordinator died before committing it: garbage, to be removed."""
        self.counter += 1
        write_payload(self.root, "train", hashlib.sha256(f"orphan{self.counter}".encode()).hexdigest()[:32],
                      pd.DataFrame({"x": [self.counter]}))

    @precondition(lambda self: len(self.renamed) < len(RUNS))
    @rule(run=st.sampled_from(RUNS))
    def rename(self, run: str) -> None:
        if run not in self.renamed:
            (self.root / "runs" / run).rename(self.root / "runs" / f"{run}-moved")
            self.renamed.add(run)

    @precondition(lambda self: bool(self.renamed))
    @rule()
    def rename_back(self) -> None:
        run = sorted(self.renamed)[0]
        (self.root / "runs" / f"{run}-moved").rename(self.root / "runs" / run)
        self.renamed.discard(run)

    @rule()
    def drop_refs(self) -> None:
        """The catalog loses its refs table's rows (a damaged or replaced catalog)."""
        if not (self.root / "catalog.sqlite").exists():
            return
        db = sqlite3.connect(self.root / "catalog.sqlite")
        db.execute("DELETE FROM refs")
        db.commit()
        db.close()

    @rule(run=st.sampled_from(RUNS))
    def drop_refs_file(self, run: str) -> None:
        folder = self.root / "runs" / (f"{run}-moved" if run in self.renamed else run)
        (folder / "refs.jsonl").unlink(missing_ok=True)

    @rule()
    def drop_catalog(self) -> None:
        for name in ("catalog.sqlite", "catalog.sqlite-wal", "catalog.sqlite-shm"):
            (self.root / name).unlink(missing_ok=True)

    @rule()
    def rebuild(self) -> None:
        try:
            store_rebuild.rebuild(self.root, remove_orphans=True)
        except StoreError as exc:
            assert self.renamed and "holds the manifest" in str(exc)

    @rule()
    def fsck_yes(self) -> None:
        try:
            store_fsck.check(self.root, fix=True)
        except StoreError:
            pass

    @rule()
    def gc(self) -> None:
        CliRunner().invoke(main, ["gc", "--yes", "--store", str(self.root)])

    @invariant()
    def no_referenced_payload_is_lost(self) -> None:
        for (_, stage, _, _), key in self.slots.items():  # an older key of a slot is superseded: gc may take it
            path = self.root / object_path(stage, key, "parquet")
            assert path.exists(), f"payload {key} was deleted"
            assert hashlib.sha256(path.read_bytes()).hexdigest() == self.kept[key], f"payload {key} changed"


StoreMachine.TestCase.settings = settings(max_examples=30, stateful_step_count=14, deadline=None,
                                          suppress_health_check=[HealthCheck.too_slow])
test_no_referenced_payload_is_ever_lost = StoreMachine.TestCase


def test_a_slot_rerun_whose_ref_was_not_written_keeps_its_payload_through_gc() -> None:
    """Found by the machine: a slot's job ran again (new code, a new key), was logged, and its coordinator
    died before the ref. The job log's newer key is what the run uses, so gc may not take it."""
    machine = StoreMachine()
    try:
        machine.make_runs()
        machine.job(run="a", slot=0, killed=False)
        machine.fsck_yes()
        machine.job(run="a", slot=0, killed=True)
        machine.gc()
        machine.no_referenced_payload_is_lost()
    finally:
        machine.teardown()
