"""The main job's allocator setting (saddlestack._allocator): freed memory is reused, not faulted in afresh."""
import os
import platform
import subprocess
import sys

import pytest

CODE = """
import resource, sys, numpy as np
from saddlestack._allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.ones(2**25); del a  # 256 MiB written and freed
f0 = faults(); b = np.ones(2**25); f1 = faults()  # the same again
print(int(kept), f1 - f0)
"""


def _faults(mode, **env):
    out = subprocess.run([sys.executable, "-c", CODE, mode], env=dict(os.environ, **env), check=True,
                         capture_output=True, text=True).stdout.split()
    return bool(int(out[0])), int(out[1])


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_freed_memory_is_reused_without_page_faults():
    # The kernel's own count of page faults, in fresh processes: a second 256 MiB array faults
    # every page in again (640 faults here, 2 MiB pages and 4 KiB ones; 65536 without
    # transparent huge pages) unless the first one's memory stayed in the heap, when it
    # faults none (0 seen; 1/8 of the default's count allows for a stray page of numpy's).
    kept, with_keep = _faults("keep")
    assert kept
    _, default = _faults("default")
    assert default >= 64
    assert with_keep < default / 8
    # the opt-out leaves the allocator as it is
    kept, opted_out = _faults("keep", SADDLESTACK_RETURN_MEMORY="1")
    assert not kept and opted_out >= 64
