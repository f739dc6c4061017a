"""``tracer.heap``: the malloc thresholds that let numpy's temporaries reuse pages."""

import subprocess
import sys

import pytest

# a batch's pattern: many arrays alive at once (1 MiB each here), then all freed
PATTERN = """
import resource, numpy as np
{setup}
def batch():
    arrays = [np.ones(1 << 18, np.float32) for _ in range(24)]
    return sum(float(a[0]) for a in arrays)
batch()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    batch()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(setup: str) -> int:
    out = subprocess.run([sys.executable, "-c", PATTERN.format(setup=setup)], check=True,
                         capture_output=True, text=True)
    return int(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_arrays_are_reused_instead_of_faulted_in_again():
    untuned = _faults("")
    tuned = _faults("from tracer.heap import keep_freed_memory; assert keep_freed_memory()")
    assert untuned > 10 * 24 * 64  # each batch maps its 24 MiB afresh: 256 faults per MiB
    assert tuned < untuned / 20
