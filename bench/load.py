"""Latency under load: small requests on an idle server, beside a flood of large ones, and under a mixed load.

    python bench/load.py BUNDLE_DIR [--flood-points 2000000] [--seconds 20] [--fit-mesh MESH] [--output FILE]

Serves a copy of the bundle with a real ``lipsdf serve`` (its own process, on loopback) and drives it with asyncio
and httpx from this process. Four phases per server configuration (and one per ``--rates`` value):

1. idle: 200 small requests (1-1000 points, value, JSON), one at a time;
2. small load: 8 clients sending such requests for ``--seconds``, nothing else;
3. flood: the same 8 clients while one more sends ``--flood-points`` binary value requests back to back; the p99
   of the small ones against phase 2's is the fair-sharing measure (issue 17: within 5x of the same requests
   on an otherwise idle server);
4. mix: 32 clients in a closed loop (each sends again when answered) for ``--seconds`` after a ``--ramp-up``
   in which they start one after another (not timed) over two models (the
   bundle stored twice, ``m`` and ``m2``): small value / gradient / clearance requests, JSON and binary, a
   250k-point binary request now and then, raycasts and model listings; with ``--fit-mesh``, a fit job of that mesh (``--fit-preset``, default ``fast``) is submitted as
   the mix starts and runs beside it in the server's embedded worker (``LIPSDF_WORKER_NICE`` sets how much it
   yields), and the report says which stage it reached;
5. with ``--rates R ...``: the mix's requests arriving open loop at R a second (Poisson, over at most 32
   connections, latency counted from each arrival), one phase per rate: the closed loop saturates the server
   whatever its speed, these say what a user sees at a given offered load.

Each ``--config NAME:key=value[,key=value]`` is a server configuration (extra ``LIPSDF_*`` settings); they run
one after the other, ``--rounds`` times in turn, so they are compared on one machine in one run (this machine's
speed drifts between runs: compare within a run only). The default compares the query pool's two orders,
``query_scheduling`` small_first (the default) and fifo. Reports p50 / p95 / p99 latency per kind, counts by
status and the server's peak RSS.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import read_bundle  # noqa: E402
from lipsdf.service.core.query_activity import WAITING_MESSAGE  # noqa: E402
from serve_process import current_rss_mb, peak_rss_mb, serve  # noqa: E402 - bench/ is the script's directory

NPY = {"content-type": "application/x-npy", "accept": "application/x-npz"}
MODELS = ("m", "m2")
MIX_CLIENTS = 32


def npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array, dtype=np.float32))
    return buffer.getvalue()


def loopback_client(url: str, timeout: float) -> httpx.AsyncClient:
    """A client for plain HTTP on loopback, without a TLS context: building one loads the CA bundle, about 25 ms
    of this process's one thread per client, which stalled every request in flight for 0.8 s as the mix's 32
    clients started (their first requests were most of its p99 before session 17)."""
    return httpx.AsyncClient(base_url=url, timeout=timeout, verify=False)


class Recorder:
    def __init__(self, measure_from: float = 0.0):
        self.fit_stages: dict[str, int] = {}  # the fit job's stage -> times seen (twice a second)
        self.fit_job: tuple[str, float] | None = None  # the fit job's URL path and when it was submitted
        self.latency: dict[str, list[float]] = {}
        self.status: dict[int, int] = {}
        # requests started before this perf_counter time (the phase's ramp-up) count in status, not in latency
        self.measure_from = measure_from
        self.ramp_up_requests = 0
        self.started = time.perf_counter()
        self.ended: float | None = None
        self.timeline: list[tuple[float, str, float]] = []  # (seconds into the phase at its end, kind, latency s)
        self.rss: list[tuple[float, float]] = []  # (seconds into the phase, the serving processes' RSS in MB)

    async def send(self, client: httpx.AsyncClient, kind: str, method: str, path: str, *, due: float | None = None,
                   **kwargs):
        """One request; its latency counts from ``due`` (a perf_counter time) when given: an open-loop
        arrival that waited for a free connection has waited as its user would."""
        started = time.perf_counter() if due is None else due
        response = await client.request(method, path, **kwargs)
        if started >= self.measure_from:
            now = time.perf_counter()
            self.latency.setdefault(kind, []).append(now - started)
            self.timeline.append((now - self.started, kind, now - started))
        else:
            self.ramp_up_requests += 1
        self.status[response.status_code] = self.status.get(response.status_code, 0) + 1
        return response

    def rows(self) -> list[tuple[str, int, float, float, float, float]]:
        """(kind, requests, requests a second over the timed part of the phase, p50, p95, p99 ms) per kind."""
        timed_s = max((self.ended or time.perf_counter()) - max(self.started, self.measure_from), 1e-9)
        return [(kind, len(values), len(values) / timed_s, *np.percentile(np.array(values) * 1e3, [50, 95, 99]))
                for kind, values in sorted(self.latency.items())]


def small_points(rng, world):
    return world(rng.uniform(-1.0, 1.0, size=(int(rng.integers(1, 1001)), 3)))


async def idle_phase(url, world, rng) -> Recorder:
    recorder = Recorder()
    async with loopback_client(url, 120) as client:
        for _ in range(200):
            await recorder.send(client, "small value (idle)", "POST", "/v1/models/m/value",
                                json={"points": small_points(rng, world).tolist()})
    return recorder


async def flood_phase(url, world, rng, flood_points: int, seconds: float, flooding: bool = True) -> Recorder:
    """8 clients sending small requests for ``seconds``, beside one flooding client (or, with ``flooding`` false,
    alone: the same small load on an otherwise idle server, the baseline of the fair-sharing ratio)."""
    recorder = Recorder()
    big = npy(world(rng.uniform(-1.0, 1.0, size=(flood_points, 3)))) if flooding else b""
    stop = time.monotonic() + seconds
    kind = "small value (beside the flood)" if flooding else "small value (8 clients, no flood)"

    async def flood():
        async with loopback_client(url, 600) as client:
            while time.monotonic() < stop:
                await recorder.send(client, f"flood value ({flood_points:,} points, binary)", "POST",
                                    "/v1/models/m/value", content=big, headers=NPY)

    async def small(seed):
        local = random.Random(seed)
        async with loopback_client(url, 600) as client:
            await asyncio.sleep(0.5)  # let the flood start
            while time.monotonic() < stop:
                points = small_points(np.random.default_rng(local.randrange(1 << 30)), world)
                await recorder.send(client, kind, "POST", "/v1/models/m/value", json={"points": points.tolist()})

    await asyncio.gather(*([flood()] if flooding else []), *(small(i) for i in range(8)))
    return recorder


async def mix_request(recorder: Recorder, client: httpx.AsyncClient, local, world, scale: float, large: bytes,
                      due: float | None = None):
    """One request of the mix, drawn with ``local``: small value (JSON) / gradient / clearance (binary) 30 / 20 /
    20%, raycasts of 100 rays 10%, a 250k-point value 3%, model listings the rest; over both models."""
    choice = local.random()
    points = small_points(local, world)
    model = MODELS[int(local.integers(len(MODELS)))]
    if choice < 0.3:
        await recorder.send(client, "small value (JSON)", "POST", f"/v1/models/{model}/value",
                            json={"points": points.tolist()}, due=due)
    elif choice < 0.5:
        await recorder.send(client, "small gradient (binary)", "POST", f"/v1/models/{model}/gradient",
                            content=npy(points), headers=NPY, due=due)
    elif choice < 0.7:
        spheres = np.column_stack([points, local.uniform(0.01, 0.05, len(points)) * scale])
        await recorder.send(client, "small clearance (binary)", "POST", f"/v1/models/{model}/clearance",
                            content=npy(spheres), headers=NPY, due=due)
    elif choice < 0.8:
        origins = world(local.normal(size=(100, 3)) * 2.0)
        rays = np.hstack([origins, world(np.zeros((100, 3))) - origins])
        await recorder.send(client, "raycast (100 rays, binary)", "POST", f"/v1/models/{model}/raycast",
                            content=npy(rays), headers=NPY, due=due)
    elif choice < 0.83:
        await recorder.send(client, "large value (250k, binary)", "POST", f"/v1/models/{model}/value",
                            content=large, headers=NPY, due=due)
    else:
        await recorder.send(client, "model listing", "GET", "/v1/models", due=due)


async def offered_phase(url, world, scale, rng, seconds: float, rate: float) -> Recorder:
    """The mix's requests arriving at ``rate`` a second (Poisson, open loop) over at most 32 connections.

    Unlike the mix's closed loop, where each client sends again as soon as it is answered and so keeps the
    server saturated whatever its speed, the arrivals here do not wait for answers: the latencies say what a
    user sees at that offered load. A request counts from its arrival, connection wait included.
    """
    recorder = Recorder()
    large = npy(world(rng.uniform(-1.0, 1.0, size=(250_000, 3))))
    local = np.random.default_rng(int(rng.integers(1 << 30)))
    connections = [loopback_client(url, 600) for _ in range(32)]
    free: asyncio.Queue = asyncio.Queue()
    for connection in connections:
        free.put_nowait(connection)

    async def arrive(due: float, seed: int):
        client = await free.get()
        try:
            await mix_request(recorder, client, np.random.default_rng(seed), world, scale, large, due=due)
        finally:
            free.put_nowait(client)

    tasks = []
    due = time.perf_counter()
    stop = due + seconds
    while True:
        due += local.exponential(1.0 / rate)
        if due >= stop:
            break
        await asyncio.sleep(max(0.0, due - time.perf_counter()))
        tasks.append(asyncio.create_task(arrive(due, int(local.integers(1 << 30)))))
    await asyncio.gather(*tasks)
    for connection in connections:
        await connection.aclose()
    return recorder


async def mix_phase(url, world, scale, rng, seconds: float, fit: tuple[Path, str] | None = None,
                    ramp_up_s: float = 0.0, server_pid: int | None = None) -> Recorder:
    """32 closed-loop clients for ``ramp_up_s + seconds``; they start one after another over the ramp-up (as
    locust spawns users), and the requests started during it are not timed: 32 clients starting at once
    measure their connections' set-up burst, not the server's steady state (bench/results/load.md, session 24)."""
    recorder = Recorder(measure_from=time.perf_counter() + ramp_up_s)
    stop = time.monotonic() + ramp_up_s + seconds
    large = npy(world(rng.uniform(-1.0, 1.0, size=(250_000, 3))))

    async def client_loop(seed):
        local = np.random.default_rng(seed)
        await asyncio.sleep(ramp_up_s * seed / MIX_CLIENTS)
        async with loopback_client(url, 600) as client:
            while time.monotonic() < stop:
                await mix_request(recorder, client, local, world, scale, large)

    async def fit_job():
        mesh, preset = fit
        async with loopback_client(url, 600) as client:
            response = await client.post("/v1/jobs", files={"mesh": (mesh.name, mesh.read_bytes(), "application/octet-stream")},
                                         data={"options": json.dumps({"preset": preset}), "model_id": "fitted"})
            response.raise_for_status()
            job = f"/v1/jobs/{response.json()['id']}"
            recorder.fit_job = (job, time.monotonic())
            while time.monotonic() < stop:
                await asyncio.sleep(0.5)
                state = (await client.get(job)).json()
                stage = state["stage"] + (" (waiting for queries)" if state["message"] == WAITING_MESSAGE else "")
                recorder.fit_stages[stage] = recorder.fit_stages.get(stage, 0) + 1

    async def sample_rss():
        while time.monotonic() < stop:
            recorder.rss.append((time.perf_counter() - recorder.started, current_rss_mb(server_pid)))
            await asyncio.sleep(0.5)

    await asyncio.gather(*(client_loop(i) for i in range(MIX_CLIENTS)), *([fit_job()] if fit else []),
                         *([sample_rss()] if server_pid else []))
    recorder.ended = time.perf_counter()
    return recorder


def wait_for_fit(url: str, fit_job: tuple[str, float], timeout_s: float = 900.0) -> str:
    """How the mix's fit job ended, and how long after its submission (it may run on after the mix)."""
    job, submitted = fit_job
    while True:
        state = httpx.get(f"{url}{job}", timeout=30).json()
        waited = state.get("waited_for_queries_s")
        if state["state"] in ("succeeded", "failed", "cancelled"):
            return (f"{state['state']} {time.monotonic() - submitted:.0f} s after its submission"
                    + (f", {waited:.1f} s of it waiting for queries" if waited is not None else ""))
        if time.monotonic() - submitted > timeout_s:
            return f"was still {state['state']} ({state['stage']}) {timeout_s:.0f} s after its submission"
        time.sleep(0.5)


def run_phase(coroutine) -> Recorder:
    """Run one phase; its recorder's end is when it returned (the requests a second count to it)."""
    recorder = asyncio.run(coroutine)
    recorder.ended = recorder.ended or time.perf_counter()
    return recorder


def run_configuration(label: str, settings: dict, args, world, scale) -> list[str]:
    """One server configuration's four phases, on a store of its own (a fit job left queued stays there)."""
    with tempfile.TemporaryDirectory() as temporary:
        store = Path(temporary) / "store"
        for model in MODELS:
            shutil.copytree(args.bundle, store / model)
        return _run_phases(store, label, settings, args, world, scale)


def _run_phases(store: Path, label: str, settings: dict, args, world, scale) -> list[str]:
    rng = np.random.default_rng(0)
    lines = []
    fit = (args.fit_mesh, args.fit_preset) if args.fit_mesh else None
    # every process of the server loads both models and builds their certificates before it accepts a connection
    settings = {"warm_at_start": "true", **settings}
    with serve(store, query_threads=args.threads, workers=1 if fit else 0, settings=settings) as (url, server):
        # loads the models and builds their certificates before timing
        for model in MODELS:
            httpx.post(f"{url}/v1/models/{model}/warm", params={"wait_s": 120}, timeout=130)
        recorders = [run_phase(idle_phase(url, world, rng)),
                     run_phase(flood_phase(url, world, rng, args.flood_points, args.seconds, flooding=False)),
                     run_phase(flood_phase(url, world, rng, args.flood_points, args.seconds)),
                     run_phase(mix_phase(url, world, scale, rng, args.seconds, fit, args.ramp_up, server.pid))]
        phases = ["idle", "small load", "flood", "mix"]
        for rate in args.rates:
            recorders.append(run_phase(offered_phase(url, world, scale, rng, args.seconds, rate)))
            phases.append(f"offered {rate:g}/s")
        rss = peak_rss_mb(server.pid)
        fit_outcome = wait_for_fit(url, recorders[3].fit_job) if fit else None
    idle_p99 = np.percentile(recorders[0].latency["small value (idle)"], 99)
    alone_p99 = np.percentile(recorders[1].latency["small value (8 clients, no flood)"], 99)
    beside = recorders[2].latency.get("small value (beside the flood)", [np.nan])
    lines.append(f"### {label}")
    lines.append("")
    lines.append("| phase | request kind | requests | requests/s | p50 ms | p95 ms | p99 ms |")
    lines.append("| --- | --- | --- | --- | --- | --- | --- |")
    for phase, recorder in zip(phases, recorders):
        for kind, count, rate, p50, p95, p99 in recorder.rows():
            lines.append(f"| {phase} | {kind} | {count} | {rate:.1f} | {p50:.1f} | {p95:.1f} | {p99:.1f} |")
    statuses = {}
    for recorder in recorders:
        for status, count in recorder.status.items():
            statuses[status] = statuses.get(status, 0) + count
    lines.append("")
    lines.append(f"Small requests beside the flood: p99 {np.percentile(beside, 99) * 1e3:.1f} ms, "
                 f"{np.percentile(beside, 99) / alone_p99:.1f}x the same 8 clients' {alone_p99 * 1e3:.1f} ms without "
                 f"the flood ({np.percentile(beside, 99) / idle_p99:.1f}x one client's {idle_p99 * 1e3:.1f} ms, "
                 f"one request at a time). Statuses: "
                 f"{', '.join(f'{k}: {v}' for k, v in sorted(statuses.items()))}. Peak RSS of the server "
                 f"{rss:.0f} MB (each serving process's peak, summed). The mix's ramp-up: "
                 f"{recorders[3].ramp_up_requests} requests started in its first {args.ramp_up:g} s, not timed.")
    if fit:
        seen = recorders[3].fit_stages
        lines.append(f"The fit job ({args.fit_mesh.name}, `{args.fit_preset}`) during the mix, its stage twice a "
                     f"second: {', '.join(f'{stage} {count / 2:g} s' for stage, count in seen.items())}. "
                     f"It {fit_outcome}.")
    lines.append("")
    MIX_RECORDS.append((label, recorders[3]))
    return lines


MIX_RECORDS: list[tuple[str, Recorder]] = []  # every configuration's mix, for --plot


def plot_mixes(path: Path, ramp_up_s: float) -> None:
    """Per configuration: the mix's requests' latencies as they ended, by kind, and the server's RSS over time."""
    import matplotlib  # noqa: PLC0415 - only for --plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    figure, axes = plt.subplots(len(MIX_RECORDS), 2, figsize=(13, 3.2 * len(MIX_RECORDS)), squeeze=False,
                                gridspec_kw={"width_ratios": [3, 1]})
    for (label, recorder), (latency_axis, rss_axis) in zip(MIX_RECORDS, axes):
        kinds = sorted({kind for _, kind, _ in recorder.timeline})
        for kind in kinds:
            points = np.array([(t, latency) for t, k, latency in recorder.timeline if k == kind])
            latency_axis.scatter(points[:, 0], points[:, 1] * 1e3, s=3, label=kind)
        latency_axis.axhline(250, color="k", linestyle=":", linewidth=1)
        latency_axis.axvline(ramp_up_s, color="grey", linestyle="--", linewidth=1)
        latency_axis.set_yscale("log")
        latency_axis.set_ylabel("latency ms")
        latency_axis.set_title(f"{label}: the mix (dotted: 250 ms; dashed: end of the ramp-up)", fontsize=9)
        latency_axis.legend(fontsize=6, markerscale=3, loc="upper left", ncol=2)
        if recorder.rss:
            samples = np.array(recorder.rss)
            rss_axis.plot(samples[:, 0], samples[:, 1])
        rss_axis.set_ylabel("server RSS MB")
        rss_axis.set_ylim(bottom=0)
    for axis in axes[-1]:
        axis.set_xlabel("seconds into the mix")
    figure.tight_layout()
    figure.savefig(path, dpi=90)


def parse_configuration(text: str) -> tuple[str, dict]:
    name, _, pairs = text.partition(":")
    return name, dict(pair.split("=", 1) for pair in pairs.split(",") if pair)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--flood-points", type=int, default=2_000_000)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", type=Path)
    parser.add_argument("--config", action="append", default=[],
                        help="NAME:key=value[,key=value]: a server configuration (LIPSDF_* settings)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--ramp-up", type=float, default=2.0,
                        help="seconds over which the mix's clients start, before its --seconds; not timed")
    parser.add_argument("--fit-mesh", type=Path, help="a mesh fitted by a job submitted as the mix starts")
    parser.add_argument("--fit-preset", default="fast")
    parser.add_argument("--plot", type=Path, help="a PNG of every configuration's mix: latencies over time, RSS")
    parser.add_argument("--rates", type=float, nargs="*", default=[],
                        help="after the mix, the same requests arriving open loop at each of these rates a second")
    args = parser.parse_args(argv)
    bundle = read_bundle(args.bundle)
    configurations = [parse_configuration(text) for text in args.config] or [
        ("query_scheduling = small_first (default)", {"query_scheduling": "small_first"}),
        ("query_scheduling = fifo (before)", {"query_scheduling": "fifo"})]

    def world(x):
        return bundle.center + bundle.scale * np.asarray(x)

    lines = ["# Load benchmark", "",
             f"`python bench/load.py {args.bundle} --flood-points {args.flood_points} --seconds {args.seconds:g}`, "
             f"`lipsdf serve` with {args.threads} query threads on loopback, clients in the bench's process.", ""]
    for round_index in range(args.rounds):
        for name, settings in configurations:
            label = f"{name}, round {round_index + 1}" if args.rounds > 1 else name
            lines += run_configuration(label, settings, args, world, bundle.scale)
    text = "\n".join(lines) + "\n"
    if args.plot:
        plot_mixes(args.plot, args.ramp_up)
    print(text)
    if args.output:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
