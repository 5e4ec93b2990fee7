"""python -m tools.hog [N] [--seconds S] — keep N CPU cores busy (default 2), to run the test
suite on a machine whose cores are loaded by other work (`make hog`). Each worker is its own
process spinning in pure Python; Ctrl-C or SIGTERM (or --seconds) stops them all."""

from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import sys
import time


def spin(deadline: float) -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    x = 0
    while deadline <= 0 or time.monotonic() < deadline:
        for _ in range(100_000):
            x = (x * 1_103_515_245 + 12_345) & 0x7FFFFFFF


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.hog", description=__doc__)
    p.add_argument("n", nargs="?", type=int, default=2, help="busy processes (default 2)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: never)")
    a = p.parse_args(argv)
    if a.n < 1 or a.seconds < 0:
        p.error("N must be >= 1 and --seconds >= 0")
    deadline = time.monotonic() + a.seconds if a.seconds else 0.0
    workers = [mp.Process(target=spin, args=(deadline,), daemon=True) for _ in range(a.n)]
    for w in workers:
        w.start()
    print(f"hog: {a.n} busy processes {[w.pid for w in workers]}"
          f"{f' for {a.seconds:g} s' if a.seconds else ' (Ctrl-C stops)'}", file=sys.stderr)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        for w in workers:
            w.join()
    except KeyboardInterrupt:
        pass
    finally:
        for w in workers:
            w.terminate()
    return 0


if __name__ == "__main__":
    sys.exit(main())
