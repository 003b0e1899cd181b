"""`make bench`: every benchmark of the product in one run, ours printed beside the alternatives.

Each bench_*.py prints its own table; this runs them one after another in fresh processes (so one's memory
does not count against another's) and reports which failed. Timings are wall-clock on this machine, best of a
few repeats; see each script for what exactly is measured.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

BENCHES = ["bench_speedcore.py", "bench_process.py", "bench_fusion.py", "bench_daemon.py"]


def main() -> int:
    here = Path(__file__).resolve().parent
    failed = []
    for name in BENCHES:
        script = here / name
        print(f"\n=== {name} ===", flush=True)
        if not script.exists():
            print(f"missing: {script}")
            failed.append(name)
            continue
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(script), *sys.argv[1:]])
        print(f"--- {name}: exit {rc}, {time.perf_counter() - t0:.1f} s", flush=True)
        if rc != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
