"""`make bench`: run every benchmark and print its figures (medians of repeats).

    python -m bench [NAME ...]     # names: navigation gp planner link mavlink view guarantee soak
    (soak, the chaos soak, runs only when named: `make soak`, `python -m bench.bench_soak -h`)
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys
import time

BENCHES = {
    "navigation": "bench.bench_navigation",
    "gp": "bench.bench_gp",
    "planner": "bench.bench_planner",
    "link": "bench.bench_link",
    "mavlink": "bench.bench_mavlink",
    "view": "bench.bench_view",
    "guarantee": "bench.bench_guarantee",
    "soak": "bench.bench_soak",
}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", metavar="NAME",
                   help=f"benchmarks to run (default all: {' '.join(BENCHES)})")
    names = p.parse_args(argv).names or [n for n in BENCHES if n != "soak"]
    if unknown := [n for n in names if n not in BENCHES]:
        p.error(f"unknown benchmark {' '.join(unknown)}; choose from {' '.join(BENCHES)}")
    failed = []
    for n in names:
        print(f"\n=== bench {n} ===", flush=True)
        t0 = time.perf_counter()
        mod = importlib.import_module(BENCHES[n])
        fn = mod.main
        saved, sys.argv = sys.argv, [BENCHES[n]]   # benches parse their own (empty) argv
        try:
            rc = fn([]) if inspect.signature(fn).parameters else fn()
        finally:
            sys.argv = saved
        print(f"=== {n} done in {time.perf_counter() - t0:.1f} s ===", flush=True)
        if rc:
            failed.append(n)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
