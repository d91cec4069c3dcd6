import numpy as np
import pytest

from avi_orch.learners.sampling import standard_normal


def test_compiled_normals_are_numpys_stream():
    """ARS's perturbations, and every draw after them, are what ``rng.standard_normal`` gives."""
    ours, numpys = np.random.default_rng(11), np.random.default_rng(11)
    out = np.empty((30, 1022))
    for _ in range(3):
        assert np.array_equal(standard_normal(ours, out), numpys.standard_normal((30, 1022)))
        assert ours.uniform() == numpys.uniform()  # the bit generator advanced by as much
    assert ours.bit_generator.state == numpys.bit_generator.state


def test_rejects_arrays_it_cannot_fill_in_place():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="out"):
        standard_normal(rng, np.empty((4, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="out"):
        standard_normal(rng, np.empty((4, 4)).T)
