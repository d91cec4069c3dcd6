"""Calling numba kernels whose on-disk cache may be damaged.

numba keeps compiled kernels in ``__pycache__``. A damaged cache file (a crash mid-write, a full
disk, a careless copy) makes loading the kernel raise, for example ``UnpicklingError``, in every
process and every run. ``call`` runs a kernel; if the first call in a process fails, it empties the
on-disk caches of the kernel and of the kernels it calls (``uses``), compiles afresh and calls
again. A second failure is the kernel's own and is raised.
"""

from __future__ import annotations

from typing import Any

_working: set[int] = set()  # kernels that ran once in this process


def call(kernel: Any, *args: Any, uses: tuple[Any, ...] = ()) -> Any:
    if id(kernel) in _working:
        return kernel(*args)
    try:
        out = kernel(*args)
    except Exception:
        for dispatcher in (kernel, *uses):
            dispatcher._cache.flush()  # drops the index: the next call compiles and saves anew
        out = kernel(*args)
    _working.add(id(kernel))
    return out
