"""jaxdenoise.memory: glibc's allocator set to keep freed memory, where there is glibc."""

import subprocess
import sys

import numpy as np

from jaxdenoise.memory import retain_freed_memory


def test_retain_freed_memory_takes_effect_and_large_buffers_still_work():
    # in a process of its own: the setting is process-wide
    code = ("from jaxdenoise.memory import retain_freed_memory\n"
            "import numpy as np\n"
            "ok = retain_freed_memory()\n"
            "a = [np.ones(64 * 2**20 // 8) for _ in range(3)]  # blocks above every mmap threshold\n"
            "del a\n"
            "b = np.full(64 * 2**20 // 8, 2.0)\n"
            "print(ok, float(b.sum()) == 2.0 * b.size)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    expect = "True True" if sys.platform.startswith("linux") else "False True"
    assert out.stdout.split() == expect.split()


def test_retain_freed_memory_is_a_no_op_off_linux(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert retain_freed_memory() is False
    assert np.ones(3).sum() == 3.0
