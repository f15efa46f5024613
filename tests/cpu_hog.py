"""A busy machine for a test: `with cpu_hog(2):` keeps two CPUs busy at normal priority.

stress-ng (Debian's package, installed by scripts/system-deps.sh) when it is there, as
scripts/stress-ci.sh uses; else as many Python processes spinning, which load a core just
the same. Stopped and reaped on leaving, whatever happened inside."""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
from collections.abc import Iterator

SPIN = "while True: pass"


@contextlib.contextmanager
def cpu_hog(cpus: int) -> Iterator[str]:
    """Yields what is hogging ("stress-ng" or "python")."""
    if cpus <= 0:
        yield "nothing"
        return
    if shutil.which("stress-ng"):
        procs = [subprocess.Popen(["stress-ng", "--cpu", str(cpus), "--timeout", "900s", "--quiet"],
                                  stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)]
        what = "stress-ng"
    else:
        procs = [subprocess.Popen([sys.executable, "-c", SPIN], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                 for _ in range(cpus)]
        what = "python"
    try:
        yield what
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
