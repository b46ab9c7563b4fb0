"""Resampling on a Dask cluster (paper §5: the scan is streamed once; here the stream is split over
machines, §6.1's sums are reduced on them).

A capture is partitioned into contiguous groups of views with about equal frame counts (a view is the
unit: its precompute, §5, is shared by all its frames). Each group is one task,
:func:`.resample.resample_views`, that reads its views' frames from the capture folder — which every
worker must see at the same path (a shared file system) — and returns a
:class:`~.resample.ResampleState`: the partial splat sums of F (``num`` ``(N, N, 3)``, the per-view
denominator factors, the masked-sample corrections) and, for the prior-residual estimator, the spots'
samples. Partial states are merged on the workers, adjacent pairs level by level (a tree), so the client
receives one state and finishes F itself (division, censoring; the hole filling after it is local).

Equality with a local run: the per-view lists and the samples are concatenated in view order, so the
denominators, noise sums, spot table and samples are bit-identical; only the float32 numerators are
summed in a different order (a tree over groups instead of view after view), which changes F by float
rounding — measured on the test scene at most ~1e-6 relative (``tests/core/test_distributed.py``), and
an entry within rounding of the censoring threshold may fall on the other side of it.

``connect``: an existing scheduler (``disco process --scheduler tcp://host:8786``) or a
:class:`distributed.LocalCluster` of ``workers`` single-threaded processes on the loopback
(``--workers N``; its HTTP endpoint on a free port). ``dask[distributed]`` is an optional dependency (``pip install disco[distributed]``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import InputError, ProcessingError

#: tasks per worker: more than one so that a slow view does not leave a worker idle at the end
TASKS_PER_WORKER = 2


@dataclass
class Cluster:
    """A connected Dask client; ``local`` is the :class:`distributed.LocalCluster` it started (or None)."""

    client: object
    local: object | None = None
    stats: dict = field(default_factory=dict)  # of the last distributed run (tasks, bytes, seconds)

    @property
    def n_workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    @property
    def address(self) -> str:
        return str(self.client.scheduler.address)

    def resample_state(self, ds, options, mesh, splat: bool, samples: bool, workdir=None, progress=None):
        """The engine hook of :func:`.resample.resample_capture`: :func:`resample_on_cluster`."""
        return resample_on_cluster(self, ds, options, mesh, splat, samples, workdir, progress)

    def close(self) -> None:
        self.client.close()
        if self.local is not None:
            self.local.close()

    def __enter__(self) -> "Cluster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise InputError("Dask distributed is not installed", "disco process --scheduler/--workers",
                         "pip install 'dask[distributed]' (or disco[distributed])") from exc
    return distributed


def connect(scheduler: str | None = None, workers: int = 0, timeout_s: float = 30.0) -> Cluster:
    """Connect to the scheduler at ``scheduler`` (``tcp://host:port``), or start a LocalCluster of
    ``workers`` processes (one thread each, loopback only, no dashboard)."""
    distributed = _import_distributed()
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot reach the Dask scheduler: {exc}", str(scheduler),
                             "start it with `dask scheduler` and give its tcp:// address") from exc
        return Cluster(client)
    if int(workers) < 1:
        raise InputError(f"workers = {workers}", "disco process --workers", "give a number of worker processes >= 1")
    local = distributed.LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                     host="127.0.0.1", dashboard_address=":0", silence_logs=40)
    return Cluster(distributed.Client(local), local)


def partition_views(ds, parts: int) -> list[list[int]]:
    """Contiguous groups of view indices with about equal frame counts, at most ``parts`` groups."""
    sizes = np.array([int(v.lasers.size) for v in ds.views], float)
    if sizes.size == 0:
        return []
    parts = max(1, min(int(parts), sizes.size))
    edges = np.cumsum(sizes) / sizes.sum()
    group = np.minimum((np.concatenate([[0.0], edges[:-1]]) * parts).astype(int), parts - 1)  # by each view's start
    return [np.flatnonzero(group == g).tolist() for g in range(parts) if np.any(group == g)]


def _merge(a, b):
    """Merge two adjacent partial states on a worker (``a``'s views come first)."""
    return a.merge(b)


def _task_summary(state) -> dict:
    """A partial state's bytes, frames read and busy seconds (computed where it lives)."""
    t = state.st.t
    return {"bytes": int(state.nbytes), "frames": int(state.st.c["frames_read"] + state.st.c["frames_skipped"]),
            "seconds": float(t["precompute_s"] + t["decode_s"] + t["process_s"])}


def _worker_transfer_bytes(client) -> int:
    """Bytes the workers sent so far, to each other and to the client (Dask's counter of the sizes of the results
    they sent; 0 where it has none)."""
    def count(dask_worker=None):
        return int(getattr(dask_worker, "transfer_outgoing_bytes_total", 0) or 0)

    try:
        return int(sum(client.run(count).values()))
    except Exception:  # an older distributed without the counter or a closing worker: not worth failing the run
        return 0


def resample_on_cluster(cluster: Cluster, ds, options, mesh, splat: bool, samples: bool, workdir=None,
                        progress: Callable[[int, int], object] | None = None):
    """The :class:`~.resample.ResampleState` of all of ``ds``'s views, resampled on ``cluster``'s workers
    and reduced there (module docstring). ``cluster.stats`` receives tasks, partial-state bytes, bytes sent
    between workers and to the client, per-worker tasks, frames and busy seconds, and seconds."""
    from ..geometry.mesh import make_mesh
    from .resample import ResampleState, resample_views

    client = cluster.client
    t0 = time.perf_counter()
    groups = partition_views(ds, TASKS_PER_WORKER * cluster.n_workers)
    if not groups:
        return ResampleState(mesh.n_vertices, workdir, splat, None)
    light_mesh = make_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), name=mesh.name)
    [mesh_f] = client.scatter([light_mesh], broadcast=True)
    moved0 = _worker_transfer_bytes(client)
    futures = [client.submit(resample_views, str(ds.root), g, options, mesh_f, splat, samples, pure=False,
                             key=f"disco-resample-{i}-{time.time_ns()}") for i, g in enumerate(groups)]
    if progress is not None:
        total = 3 * sum(int(v.lasers.size) for v in ds.views)
        done = 0
        distributed = _import_distributed()
        frames = {f.key: 3 * sum(int(ds.views[v].lasers.size) for v in g) for f, g in zip(futures, groups)}
        for f in distributed.as_completed(futures):
            done += frames[f.key]
            if progress(done, total) is False:
                client.cancel(futures)
                raise ProcessingError("resampling cancelled", str(ds.root))
    summaries = client.gather([client.submit(_task_summary, f, pure=False) for f in futures])
    where = client.who_has(futures)
    per_worker: dict[str, dict] = {}
    for f, s in zip(futures, summaries):
        w = per_worker.setdefault(str((where.get(f.key) or ["?"])[0]), {"tasks": 0, "frames": 0, "seconds": 0.0})
        w["tasks"] += 1
        w["frames"] += s["frames"]
        w["seconds"] += s["seconds"]
    level = futures
    while len(level) > 1:  # a tree of adjacent merges, on the workers
        nxt = [client.submit(_merge, level[i], level[i + 1], pure=False) for i in range(0, len(level) - 1, 2)]
        if len(level) % 2:
            nxt.append(level[-1])
        level = nxt
    try:
        state = level[0].result()
    except Exception as exc:
        raise ProcessingError(f"a worker failed: {type(exc).__name__}: {exc}", str(ds.root),
                              "check that every worker sees the capture folder at this path") from exc
    moved = _worker_transfer_bytes(client) - moved0
    cluster.stats = {"workers": cluster.n_workers, "tasks": len(groups), "views_per_task": [len(g) for g in groups],
                     "partial_state_bytes": [s["bytes"] for s in summaries], "per_worker": per_worker,
                     "bytes_sent_by_workers": int(moved), "bytes_to_client": int(state.nbytes),
                     "seconds": time.perf_counter() - t0}
    if state.views != [v.index for v in ds.views]:
        raise ProcessingError("the distributed run lost or reordered views", f"got {state.views}")
    return state


__all__ = ["Cluster", "connect", "partition_views", "resample_on_cluster", "TASKS_PER_WORKER"]
