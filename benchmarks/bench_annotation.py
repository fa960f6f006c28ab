"""Loopback load test of the annotation web app: simulated annotators against `datagen serve-annotation`.

    .venv/bin/python benchmarks/bench_annotation.py --annotators 100 --concurrency 20 --tasks-each 10
    .venv/bin/python benchmarks/bench_annotation.py --main-batches 100 # each annotator its own main batch
    .venv/bin/python benchmarks/bench_annotation.py -w WS --tasks DIR      # a study `datagen tasks build` wrote

Starts the server in a subprocess on a free loopback port (one uvicorn process, as in production), then
runs ``--annotators`` simulated annotators, at most ``--concurrency`` at once; each one opens its start
link, its batch page, and fetches and answers ``--tasks-each`` tasks one after the other (a fixed
number of requests in all: annotators x (2 + 2 x tasks-each); the run stops by itself). Then it stops
the server and reads the workspace's ``judgements`` table: an answer acknowledged (200 with its
judgement id) but missing there is a lost answer. Prints p50 / p95 / max latency per request kind,
the errors (non-2xx or failed connections) and the lost answers. Without ``-w``/``--tasks`` it builds
a synthetic study (tests/annotation_fixtures.py: one screening batch of 10 tasks, which every
annotator gets first).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlencode, urlsplit

import numpy as np
import orjson
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datagen.store import Workspace  # noqa: E402
from tests.annotation_fixtures import Server, StudyFixture, build_study  # noqa: E402


class _Connection:
    """One annotator's keep-alive HTTP/1.1 connection and cookie jar, written on asyncio streams: the load
    generator shares the machine with the server, and a full client (httpx) spends several times the
    server's CPU per request, which would then be measured as server latency."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.cookies: dict[str, str] = {}
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, target: str, body: bytes | None = None) -> tuple[int, dict, bytes]:
        """(status, headers with lower-case names, body); raises OSError / IncompleteReadError on a broken
        connection."""
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        head = [f"{method} {target} HTTP/1.1", f"Host: {self.host}:{self.port}"]
        if self.cookies:
            head.append("Cookie: " + "; ".join(f"{k}={v}" for k, v in self.cookies.items()))
        if body is not None:
            head += ["Content-Type: application/json", f"Content-Length: {len(body)}"]
        self.writer.write(("\r\n".join(head) + "\r\n\r\n").encode() + (body or b""))
        await self.writer.drain()
        lines = (await self.reader.readuntil(b"\r\n\r\n")).decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        headers: dict[str, str] = {}
        for line in lines[1:]:
            if not line:
                continue
            k, _, v = line.partition(":")
            k, v = k.strip().lower(), v.strip()
            if k == "set-cookie":
                name, _, value = v.split(";", 1)[0].partition("=")
                self.cookies[name.strip()] = value.strip()
            headers[k] = v
        if headers.get("transfer-encoding", "").lower() == "chunked":
            data = b""
            while size := int((await self.reader.readuntil(b"\r\n")).split(b";")[0], 16):
                data += await self.reader.readexactly(size)
                await self.reader.readexactly(2)
            await self.reader.readuntil(b"\r\n")  # the end of the (empty) trailer
        else:
            data = await self.reader.readexactly(int(headers.get("content-length", "0")))
        if headers.get("connection", "").lower() == "close":
            await self.close()
        return status, headers, data

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            try:
                await self.writer.wait_closed()
            except OSError:
                pass
            self.writer = self.reader = None


async def _annotator(host: str, port: int, pid: str, tasks_each: int, times: dict[str, list[float]],
                     errors: list[str], acked: list[str]) -> None:
    c = _Connection(host, port)

    async def timed(kind: str, method: str, target: str, body: dict | None = None) -> tuple[dict, bytes] | None:
        t0 = time.perf_counter()
        try:
            status, headers, data = await c.request(method, target, None if body is None else orjson.dumps(body))
        except (OSError, asyncio.IncompleteReadError, ValueError) as e:
            errors.append(f"{kind}: {type(e).__name__}")
            await c.close()
            return None
        times[kind].append(time.perf_counter() - t0)
        if status >= 400 or (kind == "start" and status != 302):
            errors.append(f"{kind}: HTTP {status}")
            return None
        return headers, data

    try:
        r = await timed("start", "GET", "/start?" + urlencode({"PROLIFIC_PID": pid, "STUDY_ID": "load",
                                                                 "SESSION_ID": pid}))
        if r is None:
            return
        token = r[0]["location"].rsplit("/", 1)[1]
        if await timed("page", "GET", f"/a/{token}") is None:
            return
        for i in range(tasks_each):
            r = await timed("task_fetch", "GET", f"/api/a/{token}/tasks/{i}")
            if r is None:
                return
            t = orjson.loads(r[1])
            r = await timed("submit", "POST", f"/api/a/{token}/tasks/{i}",
                            {"choice": t["letters"][i % len(t["letters"])], "quality": "acceptable"})
            if r is None:
                return
            s = orjson.loads(r[1])
            acked.append(s["judgement_id"])
            if s["done"]:
                return
    finally:
        await c.close()


async def _run(base: str, annotators: int, concurrency: int,
               tasks_each: int) -> tuple[dict, list[str], list[str], float]:
    times: dict[str, list[float]] = {k: [] for k in ("start", "page", "task_fetch", "submit")}
    errors: list[str] = []
    acked: list[str] = []
    gate = asyncio.Semaphore(concurrency)
    url = urlsplit(base)

    async def one(k: int) -> None:
        async with gate:
            await _annotator(url.hostname, url.port, f"load-{k:05d}", tasks_each, times, errors, acked)

    t0 = time.perf_counter()
    await asyncio.gather(*(one(k) for k in range(annotators)))
    return times, errors, acked, time.perf_counter() - t0


def run_load(fx: StudyFixture, annotators: int = 100, concurrency: int = 20, tasks_each: int = 10,
             env: dict[str, str] | None = None) -> dict:
    """Serve ``fx`` in a subprocess, run the load, stop the server; the figures as a dict."""
    with Server(fx, env=env) as server:
        proc = psutil.Process(server.proc.pid)
        cpu0, client0 = sum(proc.cpu_times()[:2]), time.process_time()
        times, errors, acked, wall = asyncio.run(_run(server.url, annotators, concurrency, tasks_each))
        server_cpu, client_cpu = sum(proc.cpu_times()[:2]) - cpu0, time.process_time() - client0
    stored = {j for j in Workspace(fx.ws).read("judgements").column("judgement_id").to_pylist()}
    out = {"annotators": annotators, "concurrency": concurrency, "tasks_each": tasks_each,
           "requests": sum(len(v) for v in times.values()), "wall_s": wall, "server_cpu_s": server_cpu,
           "client_cpu_s": client_cpu,
           "errors": errors,
           "acknowledged": len(acked), "lost": sorted(set(acked) - stored)}
    for kind, v in times.items():
        a = np.asarray(v) * 1000
        out[kind] = {"n": len(v), "p50_ms": float(np.percentile(a, 50)) if len(a) else None,
                     "p95_ms": float(np.percentile(a, 95)) if len(a) else None,
                     "max_ms": float(a.max()) if len(a) else None}
    return out


def report(r: dict) -> str:
    lines = [f"{r['annotators']} annotators, {r['concurrency']} concurrent, {r['tasks_each']} tasks each: "
             f"{r['requests']} requests in {r['wall_s']:.1f}s ({r['requests'] / r['wall_s']:.0f} req/s); server CPU "
             f"{1000 * r['server_cpu_s'] / max(r['requests'], 1):.1f} ms per request (load generator "
             f"{1000 * r['client_cpu_s'] / max(r['requests'], 1):.1f} ms); load average "
             f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"]
    for kind in ("start", "page", "task_fetch", "submit"):
        k = r[kind]
        if k["n"]:
            lines.append(f"  {kind:<10} n={k['n']:>5}  p50 {k['p50_ms']:7.1f} ms  p95 {k['p95_ms']:7.1f} ms  "
                         f"max {k['max_ms']:7.1f} ms")
    lines.append(f"  errors {len(r['errors'])}{' ' + str(sorted(set(r['errors']))[:5]) if r['errors'] else ''}; "
                 f"acknowledged answers {r['acknowledged']}, lost {len(r['lost'])}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--annotators", type=int, default=100)
    ap.add_argument("--concurrency", type=int, default=20)
    ap.add_argument("--tasks-each", type=int, default=10)
    ap.add_argument("--main-batches", type=int, default=0,
                    help="synthetic study without screening: this many main batches of --tasks-each tasks, one per "
                         "annotator (exercises the batch assignment); 0: one screening batch that everyone gets")
    ap.add_argument("-w", "--workspace", type=Path, help="workspace of an existing study (with --tasks)")
    ap.add_argument("--tasks", type=Path, help="its tasks DIR")
    args = ap.parse_args()
    if (args.workspace is None) != (args.tasks is None):
        ap.error("-w and --tasks go together")
    with tempfile.TemporaryDirectory() as d:
        fx = (StudyFixture(args.workspace, args.tasks) if args.workspace
              else build_study(Path(d), main_batches=args.main_batches, main_tasks=args.tasks_each,
                               main_gold=min(2, args.tasks_each), screening=False) if args.main_batches
              else build_study(Path(d), main_batches=0, screening=True))
        r = run_load(fx, args.annotators, args.concurrency, args.tasks_each)
    print(report(r))
    sys.exit(1 if r["errors"] or r["lost"] else 0)


if __name__ == "__main__":
    main()
