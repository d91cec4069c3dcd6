"""The ``avi-orch`` command line (click): parses options, calls ``avi_orch.runs`` and prints.

Every error a user can cause is one line on stderr, ``avi-orch: error: <field or command>: ...``,
with exit status 2 for bad input and 1 for a run whose job kept failing; Ctrl-C exits 130.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import NoReturn

from avi_orch.cli import maintenance, reading, running  # noqa: F401  (each registers its commands on main)
from avi_orch.cli.common import main

__all__ = ["entry", "main"]


# Commands that run no jobs leave without the interpreter's teardown once all is written and flushed:
# there pyarrow's thread pool can abort a finished process ("terminate called without an active
# exception", exit -6; apache/arrow#34314). Commands that run jobs exit normally, so their pools end cleanly.
QUICK = frozenset({"runs", "status", "results", "export", "gc", "fsck", "check", "plot", "show"})


def entry() -> NoReturn:
    """The ``avi-orch`` console script (``main`` is the click group, for ``CliRunner`` and embedding)."""
    try:
        main()
        code: object = 0
    except SystemExit as exc:
        code = exc.code
    status = code if isinstance(code, int) else 0 if code is None else 1
    if next((a for a in sys.argv[1:] if not a.startswith("-")), None) in QUICK:
        logging.shutdown()
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except BrokenPipeError:  # `avi-orch results | head`: the reader has all it wanted
            pass
        os._exit(status)
    sys.exit(status)

