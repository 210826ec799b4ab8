"""Load benchmark of the annotation server over loopback, measured with a light client.

    python bench/bench_annotate_load.py [--clients 50 200] [--processes 1 2] [--frames 4]
        [--client-processes 2] [--time-limit 60] [--postgres postgresql://...]

For each backend (SQLite; PostgreSQL when ``--postgres`` or ``POPUP_TEST_POSTGRES``
names a server), each number of server processes and each number of
clients, one run on a fresh database: every client is a worker on one
keep-alive connection (raw HTTP/1.1 over asyncio streams, spread over
``--client-processes`` processes of their own). It fetches its task, then for
each of its ``--frames`` assignments submits and fetches the task again.
Printed per run: submissions and fetches per second, p50/p99 latency [ms] of
each, the CPU the server used (its processes together, in cores) and the CPU
the client used. Each run also checks that every acknowledged submission is
stored exactly once. Every run is bounded by ``--time-limit`` seconds.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from popup.annotate.loadgen import (  # noqa: E402
    make_load_job,
    new_postgres_database,
    run_light_load,
    stored_submission_ids,
)
from popup.annotate.server import ServerProcess  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU [s] of a process and all its descendants still alive (a server's processes)."""
    total = 0.0
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / TICK
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(x) for x in f.read().split()]
        except OSError:
            continue
    return total


def _client(url: str, tokens: list[str], time_limit_s: float, seed: int, out: mp.Queue) -> None:
    t0 = time.process_time()
    r = run_light_load(url, tokens, time_limit_s, seed)
    out.put({"fetch_s": r.fetch_s, "submit_s": r.submit_s, "acknowledged": r.acknowledged, "retries": r.retries,
             "failed": r.failed, "cpu_s": time.process_time() - t0})


def one_run(backend: str, pg_server: str | None, processes: int, clients: int, frames: int, client_procs: int,
            time_limit_s: float, tmp: Path) -> dict:
    db = (str(tmp / f"bench-{processes}-{clients}.db") if backend == "sqlite"
          else new_postgres_database(pg_server or "", "popup_bench_"))
    _, tokens = make_load_job(db, clients, frames, tmp / f"frames-{backend}-{processes}-{clients}")  # type: ignore[arg-type]
    toks = list(tokens.values())
    ctx = mp.get_context("fork")
    with ServerProcess(db, log=tmp / "server.log", extra=("--processes", str(processes))) as server:
        assert server.proc is not None
        time.sleep(0.5 * processes)  # every process up
        out: mp.Queue = ctx.Queue()
        parts = [toks[i::client_procs] for i in range(client_procs)]
        cpu0, t0 = cpu_s(server.proc.pid), time.perf_counter()
        procs = [ctx.Process(target=_client, args=(server.url, part, time_limit_s, 1000 * i, out))
                 for i, part in enumerate(parts) if part]
        for p in procs:
            p.start()
        results = [out.get(timeout=time_limit_s + 30) for _ in procs]
        wall = time.perf_counter() - t0
        server_cpu = cpu_s(server.proc.pid) - cpu0
        for p in procs:
            p.join(10)
    fetch = np.array([x for r in results for x in r["fetch_s"]]) * 1000
    submit = np.array([x for r in results for x in r["submit_s"]]) * 1000
    acked = [i for r in results for i in r["acknowledged"]]
    ids = stored_submission_ids(db)
    return {
        "backend": backend, "processes": processes, "clients": clients, "submissions": len(acked),
        "expected": clients * frames, "seconds": round(wall, 2),
        "submit_per_s": round(len(submit) / wall, 1), "submit_p50_ms": round(float(np.percentile(submit, 50)), 1),
        "submit_p99_ms": round(float(np.percentile(submit, 99)), 1),
        "fetch_per_s": round(len(fetch) / wall, 1), "fetch_p50_ms": round(float(np.percentile(fetch, 50)), 1),
        "fetch_p99_ms": round(float(np.percentile(fetch, 99)), 1),
        "server_cpu_cores": round(server_cpu / wall, 2),
        "client_cpu_cores": round(sum(r["cpu_s"] for r in results) / wall, 2),
        "retries": sum(r["retries"] for r in results), "failed": sum(r["failed"] for r in results),
        "lost": len(set(acked) - set(ids)), "duplicated": len(ids) - len(set(ids)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--frames", type=int, default=4, help="assignments per client")
    ap.add_argument("--client-processes", type=int, default=2)
    ap.add_argument("--time-limit", type=float, default=60.0, help="[s] per run")
    ap.add_argument("--postgres", default=os.environ.get("POPUP_TEST_POSTGRES"),
                    help="a PostgreSQL server URL (default: POPUP_TEST_POSTGRES); without one only SQLite runs")
    ap.add_argument("--json", action="store_true", help="print one JSON line per run instead of the table")
    args = ap.parse_args()
    backends = ["sqlite"] + (["postgresql"] if args.postgres else [])
    cols = ("backend", "processes", "clients", "submit_per_s", "submit_p50_ms", "submit_p99_ms", "fetch_per_s",
            "fetch_p50_ms", "fetch_p99_ms", "server_cpu_cores", "client_cpu_cores", "retries", "lost")
    if not args.json:
        print(f"{os.cpu_count()} cores; each client: 1 fetch, then {args.frames} x (submit, fetch); "
              f"{args.client_processes} client processes")
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for backend in backends:
            for processes in args.processes:
                for clients in args.clients:
                    row = one_run(backend, args.postgres, processes, clients, args.frames, args.client_processes,
                                  args.time_limit, Path(tmp))
                    ok &= row["lost"] == 0 and row["duplicated"] == 0 and row["submissions"] == row["expected"]
                    print(json.dumps(row) if args.json else "| " + " | ".join(str(row[c]) for c in cols) + " |",
                          flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
