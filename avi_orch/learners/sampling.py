"""Random draws for the learners' hot loops, compiled (numba) but from the caller's own stream.

numba's ``np.random.Generator`` support ports NumPy's algorithms onto the same bit generator, so
``standard_normal(rng, out)`` leaves ``out`` and ``rng`` exactly as ``rng.standard_normal(out=out)``
would (tests/learners/test_sampling.py checks it), about three times faster: ARS draws 30 × 1,022
normals per iteration, which took more time than the rooms rollouts themselves.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from avi_orch.compiled import call


@njit(cache=True, nogil=True)
def _fill(rng: np.random.Generator, flat: np.ndarray) -> None:
    for i in range(flat.size):
        flat[i] = rng.standard_normal()


def standard_normal(rng: np.random.Generator, out: np.ndarray) -> np.ndarray:
    """Fill the C-contiguous float64 array ``out`` with standard normals from ``rng``, in C order."""
    if out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ValueError("out: a C-contiguous float64 array")
    call(_fill, rng, out.reshape(-1))
    return out
