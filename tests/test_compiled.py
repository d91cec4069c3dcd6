"""A damaged numba cache file is repaired, not fatal (avi_orch.compiled)."""

import subprocess
import sys

KERNEL = """
from numba import njit

@njit(cache=True)
def double(x):
    return 2 * x
"""

CALL = """
import sys
sys.path.insert(0, sys.argv[1])
from avi_orch.compiled import call
import kernel
print(call(kernel.double, 21))
"""


def run(folder, code):
    return subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, timeout=120)


def test_a_damaged_kernel_cache_is_emptied_and_compiled_again(tmp_path):
    (tmp_path / "kernel.py").write_text(KERNEL)
    assert run(tmp_path, CALL).stdout.strip() == "42"  # compiles and saves the cache
    cached = list((tmp_path / "__pycache__").glob("kernel.double-*.nbc"))
    assert cached
    for f in cached:
        f.write_bytes(f.read_bytes()[:40])  # cut short, as by a crash mid-write
    plain = run(tmp_path, CALL.replace("call(kernel.double, 21)", "kernel.double(21)"))
    assert plain.returncode != 0  # numba alone fails on it, in every process
    out = run(tmp_path, CALL)
    assert out.returncode == 0 and out.stdout.strip() == "42", out.stderr
    assert run(tmp_path, CALL.replace("call(kernel.double, 21)", "kernel.double(21)")).stdout.strip() == "42"
