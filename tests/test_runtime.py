"""closecap.runtime: the allocator settings keep large freed blocks in the process."""

from __future__ import annotations

import subprocess
import sys

import pytest

# A batch-256 keypoint Jacobian builds a 12 MB result and several MB of temporaries per
# call; count the page faults of 10 calls in a fresh process, with or without tuning.
_SCRIPT = """
import resource, sys
import numpy as np
from closecap.runtime import tune_allocator
if sys.argv[1] == "tuned":
    assert tune_allocator()
from closecap.body import load_body_model
m = load_body_model("default")
rng = np.random.default_rng(0)
p = (rng.normal(scale=0.4, size=(256, 72)), rng.normal(size=(256, 10)),
     rng.normal(size=(256, 3)), rng.normal(size=(256, 3)))
for _ in range(3):
    out = m.keypoints_jacobian(*p)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    out = m.keypoints_jacobian(*p)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    res = subprocess.run(
        [sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True
    )
    return int(res.stdout.split()[-1])


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_tuned_allocator_removes_the_page_faults_of_large_batches():
    tuned = _faults("tuned")
    plain = _faults("plain")
    # 10 results of 12.4 MB are 30,000 pages; measured here: 400 faults tuned, 1,800 to
    # 33,000 untuned (glibc's dynamic thresholds depend on the allocation history)
    assert tuned < 1000
    assert tuned <= plain
