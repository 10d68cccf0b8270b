"""Measure the store's emit throughput (events/s, each committed with synchronous=FULL).

    .venv/bin/python bench/bench_store.py [--events 2000] [--dir /tmp]

Prints one line per case. For comparison it also runs synchronous=NORMAL (not what the store
uses: NORMAL may lose the last transactions on power loss, though not on a process crash).
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from study.config import load_config
from study.protocol import Study
from thrifty_core.events import Emitter, RobotAction


def _case(db: Path, n: int, arrays: bool, threads: int, sync: str) -> float:
    with Study.open(db) as s:
        # the comparison case reaches past the store's API on purpose (the store always uses FULL)
        s.store._conn.execute(f"PRAGMA synchronous={sync}")
        em = Emitter(s.store)
        rng = np.random.default_rng(0)
        arr = (
            {
                "obs": rng.normal(size=51).astype(np.float32),
                "action": rng.uniform(-1, 1, 5).astype(np.float32),
                "state": rng.normal(size=71),
            }
            if arrays
            else None
        )
        per = n // threads

        def work(r: int) -> None:
            for k in range(per):
                em(RobotAction(robot=r, fleet_step=k, arrays=arr or {}))

        t0 = time.perf_counter()
        ts = [threading.Thread(target=work, args=(r,)) for r in range(threads)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        return per * threads / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=2000)
    ap.add_argument("--dir", default=None)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        db = Path(d) / "bench.sqlite"
        Study.create(db, load_config()).close()
        for sync in ("FULL", "NORMAL"):
            for arrays in (False, True):
                for threads in (1, 3):
                    rate = _case(db, a.events, arrays, threads, sync)
                    what = "obs51+act5+state71" if arrays else "none"
                    print(f"synchronous={sync:<6} arrays={what:<18} threads={threads}: {rate:8.0f} events/s")


if __name__ == "__main__":
    main()
