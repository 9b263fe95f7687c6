"""End to end: wall time of ``python -m torchcal reproduce --quick`` (and ``--full`` with ``--full``),
from scratch (``--force``) into a temporary folder. Run: python benchmarks/bench_reproduce.py [--full]"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine  # noqa: E402


def run(mode: str) -> float:
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "torchcal", "reproduce", mode, "--force", "--out", out], check=True,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--full", action="store_true", help="also time the full reproduction (several minutes)")
    a = ap.parse_args()
    print(f"reproduce wall time ({machine()})")
    print(f"  --quick: {run('--quick'):.1f} s")
    if a.full:
        print(f"  --full:  {run('--full'):.1f} s")


if __name__ == "__main__":
    main()
