"""Soak: a real ``lipsdf serve`` under a mixed load for minutes, watched for leaks and leftovers.

    python bench/soak.py BUNDLE_DIR MESH [--minutes 10] [--clients 32] [--output bench/results/soak.md]

Starts ``lipsdf serve`` (its own process, one embedded fit worker, 2 query threads) on a temporary store
holding the bundle twice (models ``a`` and ``b``) and a scene of both, then runs, from this process, for
``--minutes``:

- 32 asyncio clients sending small requests (1-1000 points; value JSON, gradient, clearance, collision and
  sweep binary; scene value and clearance; raycasts of 100 rays), a 250k-point binary value request now and
  then, model and scene listings, scene pose updates, and re-uploads of model ``b`` (a replacing write);
- a fit job of MESH (``--preset fast``) submitted at the start and again at half time.

Every 5 s it samples the server's RSS and open file descriptors (/proc/PID). At the end it checks the store for
temporary files (staging directories, ``.tmp`` files, partial uploads). Reports latency per request kind,
counts by status, RSS and descriptors over time (a table, ``soak.png`` and the samples as ``soak.json``), and
the goals of issue 17: no 5xx other than deliberate 503s, RSS growth <= 10% after the warm-up minute (the
median of the minute after it against the median of the last minute; the peak is reported beside it), no
descriptor growth, no temporary files left.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lipsdf.service.core.bundle import bundle_to_zip, read_bundle  # noqa: E402
from load import loopback_client  # noqa: E402 - bench/ is the script's directory
from serve_process import process_sample, serve  # noqa: E402

NPY = {"content-type": "application/x-npy", "accept": "application/x-npz"}
WARM_UP_S = 60.0
SAMPLE_S = 5.0


def npy(array) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array, dtype=np.float32))
    return buffer.getvalue()


def leftovers(store: Path) -> list[str]:
    """Temporary files and staging directories anywhere in the store."""
    found = []
    for path in store.rglob("*"):
        name = path.name
        if (name.endswith(".tmp") or name.endswith(".partial") or ".tmp-" in name or ".old-" in name
                or ".deleted-" in name or (path.parent.name == "staging" and path.is_dir())):
            found.append(str(path.relative_to(store)))
    return found


class Recorder:
    def __init__(self):
        self.latency: dict[str, list[float]] = {}
        self.status: dict[int, int] = {}
        self.errors: list[str] = []

    async def send(self, client, kind, method, path, **kwargs):
        started = time.perf_counter()
        try:
            response = await client.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            self.errors.append(f"{kind}: {exc.__class__.__name__}")
            return None
        self.latency.setdefault(kind, []).append(time.perf_counter() - started)
        self.status[response.status_code] = self.status.get(response.status_code, 0) + 1
        if response.status_code >= 500 and response.status_code != 503:
            self.errors.append(f"{kind}: {response.status_code} {response.text[:200]}")
        return response


async def drive(url: str, bundle, mesh: Path, seconds: float, clients: int, samples: list, pid: int,
                recorder: Recorder) -> list[str]:
    stop = time.monotonic() + seconds
    started = time.monotonic()
    scale = bundle.scale

    def world(x):
        return bundle.center + scale * np.asarray(x)

    large = npy(world(np.random.default_rng(1).uniform(-1.0, 1.0, size=(250_000, 3))))
    replacement = bundle_to_zip(bundle.path)
    jobs: list[str] = []

    async def client_loop(seed):
        rng = np.random.default_rng(seed)
        async with loopback_client(url, 600) as client:
            while time.monotonic() < stop:
                choice = rng.random()
                points = world(rng.uniform(-1.1, 1.1, size=(int(rng.integers(1, 1001)), 3)))
                radii = rng.uniform(0.01, 0.05, len(points)) * scale
                if choice < 0.2:
                    await recorder.send(client, "value (JSON)", "POST", "/v1/models/a/value",
                                        json={"points": points.tolist()})
                elif choice < 0.3:
                    await recorder.send(client, "gradient (binary)", "POST", "/v1/models/a/gradient",
                                        content=npy(points), headers=NPY)
                elif choice < 0.4:
                    await recorder.send(client, "clearance (binary)", "POST", "/v1/models/b/clearance",
                                        content=npy(np.column_stack([points, radii])), headers=NPY)
                elif choice < 0.47:
                    await recorder.send(client, "collision (binary)", "POST", "/v1/models/a/collision",
                                        content=npy(np.column_stack([points, radii])), headers=NPY)
                elif choice < 0.52:
                    ends = points + rng.normal(size=points.shape) * 0.05 * scale
                    await recorder.send(client, "sweep (binary)", "POST", "/v1/models/a/sweep",
                                        content=npy(np.column_stack([points, ends, radii])), headers=NPY)
                elif choice < 0.64:
                    await recorder.send(client, "scene value (JSON)", "POST", "/v1/scenes/cell/value",
                                        json={"points": points.tolist()})
                elif choice < 0.72:
                    await recorder.send(client, "scene clearance (binary)", "POST", "/v1/scenes/cell/clearance",
                                        content=npy(np.column_stack([points, radii])), headers=NPY)
                elif choice < 0.8:
                    origins = world(rng.normal(size=(100, 3)) * 2.0)
                    rays = np.hstack([origins, world(np.zeros((100, 3))) - origins])
                    await recorder.send(client, "raycast (100 rays, binary)", "POST", "/v1/models/a/raycast",
                                        content=npy(rays), headers=NPY)
                elif choice < 0.82:
                    await recorder.send(client, "large value (250k, binary)", "POST", "/v1/models/a/value",
                                        content=large, headers=NPY)
                elif choice < 0.88:
                    translation = (rng.normal(size=3) * 0.2 * scale).tolist()
                    await recorder.send(client, "scene pose update", "PUT", "/v1/scenes/cell/poses",
                                        json={"poses": [{"translation": [0, 0, 0]},
                                                        {"translation": translation}]})
                elif choice < 0.885:
                    await recorder.send(client, "bundle re-upload (model b)", "POST", "/v1/models",
                                        files={"bundle": ("b.zip", replacement, "application/zip")},
                                        data={"model_id": "b"})
                elif choice < 0.94:
                    await recorder.send(client, "model listing", "GET", "/v1/models")
                else:
                    await recorder.send(client, "scene listing", "GET", "/v1/scenes")

    async def fits():
        async with loopback_client(url, 600) as client:
            for index in range(2):
                response = await recorder.send(client, "fit job submission", "POST", "/v1/jobs",
                                               files={"mesh": (mesh.name, mesh.read_bytes(),
                                                               "application/octet-stream")},
                                               data={"options": '{"preset": "fast"}', "model_id": f"fitted{index}"})
                if response is not None and response.status_code == 202:
                    jobs.append(response.json()["id"])
                await asyncio.sleep(max(0.0, started + seconds / 2 - time.monotonic()))
                if time.monotonic() > stop:
                    break

    async def sampler():
        while time.monotonic() < stop:
            samples.append((time.monotonic() - started, *process_sample(pid)))
            await asyncio.sleep(SAMPLE_S)

    await asyncio.gather(sampler(), fits(), *(client_loop(i) for i in range(clients)))
    return jobs


def percentile_rows(recorder: Recorder) -> list[str]:
    rows = []
    for kind in sorted(recorder.latency):
        values = np.array(recorder.latency[kind]) * 1e3
        rows.append(f"| {kind} | {len(values)} | {np.percentile(values, 50):.1f} | {np.percentile(values, 95):.1f} | "
                    f"{np.percentile(values, 99):.1f} |")
    return rows


def plot(samples, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, rss, fds = (np.array(column) for column in zip(*samples))
    figure, left = plt.subplots(figsize=(7, 3.2), dpi=100)
    left.plot(t / 60, rss, color="tab:blue")
    left.set_xlabel("minutes")
    left.set_ylabel("server RSS (MB)", color="tab:blue")
    right = left.twinx()
    right.plot(t / 60, fds, color="tab:orange")
    right.set_ylabel("open descriptors", color="tab:orange")
    left.axvline(WARM_UP_S / 60, color="grey", linestyle=":")
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("mesh", type=Path, help="the mesh the fit jobs fit (a small one)")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    bundle = read_bundle(args.bundle)
    with tempfile.TemporaryDirectory() as temporary:
        store = Path(temporary) / "store"
        for name in ("a", "b"):
            shutil.copytree(args.bundle, store / name)
        with serve(store, query_threads=2, workers=1) as (url, server):
            httpx.post(f"{url}/v1/scenes", json={"id": "cell", "objects": [
                {"model": "a"}, {"model": "b", "pose": {"translation": [3.0 * bundle.scale, 0, 0]}}]}, timeout=30)
            for model in ("a", "b"):  # load, build the covers and far-field bounds before timing
                httpx.post(f"{url}/v1/models/{model}/warm", params={"wait_s": 120}, timeout=130)
            httpx.post(f"{url}/v1/scenes/cell/value", json={"points": [[0, 0, 0]]}, timeout=120)
            recorder, samples = Recorder(), []
            started = time.monotonic()
            jobs = asyncio.run(drive(url, bundle, args.mesh, args.minutes * 60, args.clients, samples, server.pid,
                                     recorder))
            elapsed = time.monotonic() - started
            job_states = [httpx.get(f"{url}/v1/jobs/{job}", timeout=30).json().get("state") for job in jobs]
            # let running fits end before looking for leftovers
            end_wait = time.monotonic() + 300
            while any(state in ("queued", "running") for state in job_states) and time.monotonic() < end_wait:
                time.sleep(5)
                job_states = [httpx.get(f"{url}/v1/jobs/{job}", timeout=30).json().get("state") for job in jobs]
            final = process_sample(server.pid)
        left = leftovers(store)
    warm = [s for s in samples if s[0] >= WARM_UP_S] or samples
    # growth is judged level against level: the median RSS of the minute after the warm-up against that of
    # the run's last minute, so that a transient (a bundle re-read, two large requests' working sets) is not
    # read as growth; the peak over the first level is reported beside it
    first_level = float(np.median([s[1] for s in warm if s[0] < WARM_UP_S + 60.0] or [warm[0][1]]))
    last_level = float(np.median([s[1] for s in warm if s[0] >= warm[-1][0] - 60.0]))
    rss_peak = max(s[1] for s in warm)
    fds_after_warm_up, fds_end = warm[0][2], warm[-1][2]
    growth = last_level / first_level - 1.0
    five_xx = sum(count for status, count in recorder.status.items() if status >= 500 and status != 503)
    lines = [
        "# Soak benchmark",
        "",
        f"`python bench/soak.py {args.bundle} {args.mesh} --minutes {args.minutes:g} --clients {args.clients}`: a real "
        f"`lipsdf serve` (2 query threads, 1 embedded fit worker) on loopback, {elapsed / 60:.1f} minutes, "
        f"{sum(recorder.status.values())} requests.",
        "",
        "| request kind | requests | p50 ms | p95 ms | p99 ms |",
        "| --- | --- | --- | --- | --- |",
        *percentile_rows(recorder),
        "",
        f"Statuses: {', '.join(f'{k}: {v}' for k, v in sorted(recorder.status.items()))}; transport errors: "
        f"{len(recorder.errors) - five_xx}. Fit jobs: {', '.join(job_states) or 'none'}.",
        "",
        "| goal (issue 17) | measured | met |",
        "| --- | --- | --- |",
        f"| no 5xx other than deliberate 503s | {five_xx} | {'yes' if five_xx == 0 else 'no'} |",
        f"| RSS growth after the warm-up <= 10% (median of the minute after it -> of the last minute) | "
        f"{first_level:.0f} -> {last_level:.0f} MB ({100 * growth:+.1f}%; peak {rss_peak:.0f} MB, "
        f"{100 * (rss_peak / first_level - 1.0):+.1f}%; {final[0]:.0f} MB at the end) | "
        f"{'yes' if growth <= 0.10 else 'no'} |",
        f"| no file descriptor growth | {fds_after_warm_up} -> {fds_end} (end {final[1]}) | "
        f"{'yes' if fds_end <= fds_after_warm_up else 'no'} |",
        f"| no temporary files left in the store | {len(left)}{': ' + ', '.join(left[:5]) if left else ''} | "
        f"{'yes' if not left else 'no'} |",
        "",
        "RSS and descriptors over time (every 5 s; dotted: end of the warm-up minute): `bench/results/soak.png`.",
        "",
        "| minute | RSS MB | descriptors |",
        "| --- | --- | --- |",
        *[f"| {t / 60:.1f} | {rss:.0f} | {fds} |" for t, rss, fds in samples[::12]],
        "",
    ]
    if recorder.errors:
        lines += ["First errors:", "", *[f"- {error}" for error in recorder.errors[:10]], ""]
    text = "\n".join(lines)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
        plot(samples, args.output.with_suffix(".png"))
        args.output.with_suffix(".json").write_text(json.dumps({"samples": samples}))
    return 0 if five_xx == 0 and growth <= 0.10 and not left else 1


if __name__ == "__main__":
    sys.exit(main())
