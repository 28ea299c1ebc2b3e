"""Run a per-view job over many items: in this process, in local worker processes, or on a Ray cluster.

A *job* is a picklable callable ``job(item) -> result`` (a module-level class instance, e.g. the
depth stage's ``DepthJob``). It writes its outputs into the stage's staging folder in the workspace
and returns something small; :func:`map_unordered` yields ``(item, result, info)`` as items finish,
in any order, where ``info`` says which process on which host ran it, how long it took and that
process's peak memory. The driver (the stage's ``run``) alone opens the stage, holds the workspace
lock, checks the outputs and commits; workers only ever write files into staging.

A method with several passes (e.g. a second pass that reads the neighbours' first-pass depth) calls
``map_unordered`` once per pass: a pass's generator is exhausted only when every item of it is
written, which is the barrier the next pass needs.

Back-ends (:class:`ParallelConf`):
- ``serial`` (``workers=1``, no ``ray``): in this process, the stage's old behaviour.
- ``processes`` (``workers=N`` or ``"auto"``): a ``concurrent.futures`` pool started with
  forkserver (spawn where there is none): fork after torch has threads is unsafe. Each worker sets
  torch's threads once and is handed the job once, so a job may cache its model between items.
  A worker that dies (killed, out of memory) breaks the pool; the unfinished items are retried in
  a fresh pool up to ``retries`` times, then the run fails with one line. Finished items stay.
- ``ray`` (``ray="auto"`` or ``"host:port"``; ``auto`` honours ``RAY_ADDRESS`` as ``ray.init``
  does): one task per item asking ``num_cpus=threads`` and ``num_gpus=1`` for GPU jobs; Ray
  retries a task whose worker died. The workspace must be on storage every node mounts at the same
  path: the driver writes a random token into the staging folder and every task reads it back
  before working, so a node that cannot see the workspace fails the run with one line.
"""

from __future__ import annotations

import functools
import hashlib
import multiprocessing as mp
import os
import resource
import secrets
import signal
import socket
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from . import __version__, log
from .errors import GomvsError

TOKEN_NAME = ".gomvs-shared-token"
RAY_PIN = "ray==2.61.0"
PRELOAD = ("numpy", "torch", "cv2")  # what every per-view job uses; a missing one is skipped
INSTALL_RAY = f"pip install -e \".[ray]\" (or pip install '{RAY_PIN}')"


@dataclass(frozen=True)
class ParallelConf:
    """Where per-view work runs (never part of a stage's cache key: results do not depend on it)."""

    workers: int | str = 1
    """Local worker processes: N, or "auto" = as many as the cores allow at ``threads`` each.
    1 = in this process."""
    threads: int = 0
    """torch threads per worker (and per Ray task's CPUs); 0 = auto: the cores divided among the
    workers (1 each for "auto" and Ray). With workers=1 and 0, torch's setting is left alone."""
    ray: str | None = None
    """Ray cluster address: "auto" (RAY_ADDRESS, else the cluster `ray start` made on this
    machine) or "host:port". None = no Ray."""
    retries: int = 2
    """Times a broken local pool (a worker died) is restarted for the unfinished items."""


@dataclass(frozen=True)
class Plan:
    """A resolved ParallelConf: the back-end, worker count and torch threads per worker (None = leave)."""

    backend: str  # "serial" | "processes" | "ray"
    workers: int
    threads: int | None

    def describe(self) -> str:
        t = f", {self.threads} thread(s) each" if self.threads else ""
        if self.backend == "ray":
            return f"ray tasks{t}"
        return f"{self.workers} worker process(es){t}" if self.backend == "processes" else f"in-process{t}"


def cpu_count() -> int:
    """Cores this process may use (affinity-aware, unlike os.cpu_count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


AUTO_WORKER_MB = 2048
"""Memory kept per worker when --workers is auto. A training-free view at 640x480 peaks at about
0.8 GB in its worker and GoMVS or the normal model at DTU size at about 1.5 GB: on a machine with many
cores and little memory, auto starts fewer workers rather than swap."""


def memory_workers() -> int:
    """How many AUTO_WORKER_MB workers the memory available now holds (Linux; elsewhere no limit)."""
    try:
        with open("/proc/meminfo") as f:
            avail_kb = next(int(line.split()[1]) for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError):
        return 1 << 30
    return max(1, avail_kb // 1024 // AUTO_WORKER_MB)


def for_device(conf: ParallelConf, device_type: str) -> ParallelConf:
    """``auto`` on a local GPU means one process: the GPU does the work, and more processes would
    only split its memory. Explicit counts and Ray are left as given."""
    if conf.ray is None and device_type == "cuda" and parse_workers(conf.workers) == "auto":
        return replace(conf, workers=1)
    return conf


def parse_workers(spec: str | int) -> int | str:
    """CLI value of --workers: a positive integer or "auto"."""
    if isinstance(spec, int) or str(spec).strip().isdigit():
        n = int(spec)
        if n < 1:
            raise GomvsError(f"--workers {spec}: must be at least 1 (or auto)")
        return n
    if str(spec).strip().lower() == "auto":
        return "auto"
    raise GomvsError(f"--workers '{spec}': expected a number of worker processes or auto")


def validate(conf: ParallelConf) -> None:
    """Bad options, or --ray without Ray installed: one line before a stage does any work."""
    if conf.threads < 0:
        raise GomvsError(f"--threads {conf.threads}: must be >= 1 (or 0 = auto)")
    parse_workers(conf.workers)
    if conf.ray is not None:
        import_ray()


def resolve(conf: ParallelConf, n_items: int | None = None, quiet: bool = False) -> Plan:
    """Pick the back-end and sizes; never more workers than items. quiet: no warnings (a second look)."""
    if conf.threads < 0:
        raise GomvsError(f"--threads {conf.threads}: must be >= 1 (or 0 = auto)")
    workers = parse_workers(conf.workers)
    cores = cpu_count()
    if conf.ray is not None:
        if workers not in (1, "auto") and not quiet:
            log.warn(f"--workers {workers} is ignored with --ray: the cluster's resources decide")
        return Plan("ray", 0, conf.threads or 1)
    if workers == "auto":
        threads = conf.threads or 1
        workers = max(1, min(cores // threads, memory_workers()))
    else:
        threads = conf.threads or (max(1, cores // workers) if workers > 1 else None)
    if n_items is not None:
        workers = max(1, min(workers, n_items))
    if workers * (threads or 1) > cores and not quiet:
        log.warn(f"{workers} workers x {threads or 1} threads is more than the {cores} cores here; "
                 "they will compete (lower --workers or --threads)")
    return Plan("processes" if workers > 1 else "serial", workers, threads)


class StagingDir:
    """A stage's staging folder as seen by a worker: the ``out()`` of a StageRun without the run
    (workers write files there; only the driver, holding the workspace lock, commits)."""

    def __init__(self, folder: str | Path):
        self.dir = Path(folder)

    def out(self, *parts: str) -> Path:
        p = self.dir.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p


# ----------------------------------------------------------------------------------- the task
@dataclass
class Task:
    """What a worker runs: the job plus the shared-storage check and the bookkeeping around it."""

    job: Callable[[Any], Any]
    token_path: str
    token: str
    version: str
    threads: int | None

    def setup(self) -> None:
        """Once per worker process: torch threads, then the check that this node sees the workspace."""
        if self.threads:
            import torch

            torch.set_num_threads(self.threads)
        check_token(self.token_path, self.token, self.version)

    def __call__(self, item: Any) -> tuple[Any, dict]:
        t0, c0, start = time.perf_counter(), time.process_time(), time.time()
        result = self.job(item)
        return result, {"host": socket.gethostname(), "pid": os.getpid(), "start": start,
                        "seconds": time.perf_counter() - t0,
                        "cpu_seconds": time.process_time() - c0, "peak_rss_mb": peak_rss_mb(),
                        "nice": os.nice(0)}


def peak_rss_mb() -> float:
    """This process's peak resident memory (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_token(folder: Path) -> tuple[str, str]:
    """A fresh random token in ``folder`` (the stage's staging dir); returns (path, token)."""
    token = secrets.token_hex(16)
    path = Path(folder) / TOKEN_NAME
    from .io import atomic_write_bytes

    atomic_write_bytes(path, f"{token}\n".encode())
    return str(path), token


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """gomvs's version plus a digest of this process's own pipelines sources (.py and .c).

    The version string alone is not enough: a driver run from a checkout (a script that puts the
    tree on sys.path) and Ray workers that import an installed copy both say 0.1.0 while running
    different code, and their maps then differ from a serial run without any error.
    """
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(q for q in root.rglob("*") if q.suffix in (".py", ".c") and "__pycache__" not in q.parts):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return f"{__version__}+{h.hexdigest()[:12]}"


def check_token(path: str, token: str, version: str) -> None:
    """Fail with one line unless this process reads the driver's token (same storage, same gomvs code)."""
    host = socket.gethostname()
    try:
        seen = Path(path).read_text().strip()
    except OSError:
        seen = None
    if seen != token:
        raise GomvsError(f"node {host} cannot see the workspace ({path} is missing or different there): put the "
                         "workspace on storage every node mounts at the same path (NFS, Lustre, ...)")
    if version != code_version():
        mine = Path(__file__).resolve().parents[1]
        raise GomvsError(f"node {host} runs gomvs {code_version()} (from {mine}) but the driver runs {version}: "
                         "install the same gomvs code on every node (a driver run from a checkout needs that "
                         "checkout on the workers' PYTHONPATH)")


# ----------------------------------------------------------------------------------- back-ends
def map_unordered(job: Callable[[Any], Any], items: Sequence[Any], conf: ParallelConf, shared_dir: Path,
                  gpu: bool | None = False) -> Iterator[tuple[Any, Any, dict]]:
    """Run ``job`` on every item; yield ``(item, result, info)`` as each finishes.

    ``shared_dir`` is a folder in the workspace (the stage's staging dir) that receives the
    shared-storage token. ``gpu`` makes Ray tasks ask for one GPU each (None: when the cluster has
    GPUs; the job then resolves its device where it runs). A GomvsError raised by the
    job in any back-end reaches the caller as itself (one line).
    """
    items = list(items)
    if not items:
        return
    plan = resolve(conf, len(items))
    path, token = write_token(shared_dir)
    task = Task(job, path, token, code_version(), plan.threads)
    log.logger.debug(f"parallel: {len(items)} items, {plan.describe()}")
    if plan.backend == "serial":
        yield from _serial(task, items)
    elif plan.backend == "processes":
        yield from _processes(task, items, plan.workers, conf.retries)
    else:
        yield from _ray(task, items, conf.ray, plan.threads, gpu)


def _serial(task: Task, items: list) -> Iterator[tuple[Any, Any, dict]]:
    before = None
    if task.threads:
        import torch

        before = torch.get_num_threads()
    task.setup()
    try:
        for item in items:
            result, info = task(item)
            yield item, result, info
    finally:
        if before is not None:
            import torch

            torch.set_num_threads(before)


# -- local processes
_WORKER: dict[str, Any] = {}


def _watch_driver() -> None:
    """A worker whose driver was killed (SIGKILL: no clean shutdown) exits instead of lingering.

    The pool's queues never see EOF (every worker holds both ends) and a forkserver child's parent
    is the fork server, which itself lives as long as any worker; but the pipe multiprocessing keeps
    from the driver to each child closes when the driver dies, whoever reaps it.
    """
    driver = mp.parent_process()
    if driver is not None:
        driver.join()
        os._exit(1)


def _worker_init(task: Task) -> None:
    # Ctrl-C reaches the whole process group: the driver alone handles it (and stops the pool).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_driver, daemon=True).start()
    task.setup()
    _WORKER["task"] = task


def _worker_call(index: int, item: Any) -> tuple[int, Any, dict]:
    result, info = _WORKER["task"](item)
    return index, result, info


def _context():
    methods = mp.get_all_start_methods()
    return mp.get_context("forkserver" if "forkserver" in methods else "spawn")


def _preload(module: str) -> list[str]:
    """What the fork server imports once for all workers, so that no worker imports it itself.

    Named for real: a stage module's ``lazy_import("torch")`` is only a stub until first use, so
    preloading the stage module alone left every worker to import torch for itself, 2-6 s per
    worker and per pass (a two-pass method starts its pool twice).
    """
    return [*PRELOAD, module]


def prestart(conf: ParallelConf, n_items: int, module: str) -> None:
    """Start the fork server now if this run will use local workers, so that it imports torch while
    the driver is still planning and loading torch itself (on two cores the two overlap)."""
    if resolve(conf, n_items, quiet=True).backend != "processes":
        return
    ctx = _context()
    if ctx.get_start_method() == "forkserver":
        from multiprocessing import forkserver

        ctx.set_forkserver_preload(_preload(module))
        forkserver.ensure_running()  # returns at once: the server imports in the background


def _stop(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel what has not started and end the workers (their current item is lost)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)


def _processes(task: Task, items: list, workers: int, retries: int) -> Iterator[tuple[Any, Any, dict]]:
    ctx = _context()
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(_preload(type(task.job).__module__))  # no-op once it runs (prestart)
    todo = dict(enumerate(items))
    breaks = 0
    while todo:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                   initializer=_worker_init, initargs=(task,))
        try:
            pending = {pool.submit(_worker_call, i, it) for i, it in todo.items()}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i, result, info = fut.result()
                    yield todo.pop(i), result, info
        except BrokenProcessPool:
            breaks += 1
            if breaks > retries:
                raise GomvsError(f"a worker process died {breaks} times (killed, or out of memory: try fewer "
                                 "--workers or a smaller --max-size); finished views are kept, rerun the same "
                                 "command to resume") from None
            log.warn(f"a worker process died; restarting the pool for the {len(todo)} unfinished item(s)")
        finally:
            _stop(pool)


# -- Ray
_RAY_TASKS: dict[str, Task] = {}


def _ray_entry(token: str, holder: list, item: Any) -> tuple[Any, dict]:
    """One Ray task. ``holder`` wraps the task's object ref so that a worker fetches and sets it up
    once (Ray reuses worker processes), not once per item."""
    task = _RAY_TASKS.get(token)
    if task is None:
        import ray

        task = ray.get(holder[0])
        task.setup()
        _RAY_TASKS[token] = task
    result, info = task(item)
    import ray

    info["node"] = ray.get_runtime_context().get_node_id()[:12]
    return result, info


def import_ray():
    try:
        import ray
    except ImportError:
        raise GomvsError(f"--ray needs Ray, an optional extra: {INSTALL_RAY}") from None
    return ray


def _ray(task: Task, items: list, address: str, threads: int, gpu: bool | None
         ) -> Iterator[tuple[Any, Any, dict]]:
    ray = import_ray()
    ours = not ray.is_initialized()
    if ours:
        try:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, ValueError, RuntimeError) as e:
            first = (str(e).strip().splitlines() or [e.__class__.__name__])[0]
            raise GomvsError(f"--ray {address}: cannot connect to a Ray cluster ({first}); start one with "
                             "`ray start --head` or give its host:port") from None
    pending: list = []
    try:
        has_gpu = bool(ray.cluster_resources().get("GPU"))
        if gpu and not has_gpu:
            raise GomvsError(f"--ray {address}: the cluster has no GPU for --device cuda; use --device cpu")
        gpu = has_gpu if gpu is None else gpu
        remote = ray.remote(_ray_entry).options(num_cpus=threads, num_gpus=1 if gpu else 0, max_retries=3)
        holder = [ray.put(task)]
        refs = {remote.remote(task.token, holder, it): it for it in items}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    result, info = ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    cause = getattr(e, "cause", None)
                    if isinstance(cause, GomvsError):
                        raise GomvsError(str(cause)) from None
                    raise
                yield refs[ref], result, info
    finally:
        for ref in pending:  # stopped early (an error, Ctrl-C): do not leave tasks running
            ray.cancel(ref, force=True)
        if ours:
            ray.shutdown()


def summarize(infos: list[dict]) -> dict:
    """Per-worker figures for the manifest: items, wall and CPU seconds, peak memory per (host, pid)."""
    workers: dict[str, dict] = {}
    for info in infos:
        w = workers.setdefault(f"{info['host']}:{info['pid']}",
                               {"items": 0, "seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0})
        if "node" in info:
            w["node"] = info["node"]
        if info.get("nice"):  # Ray starts workers at nice 15: slow wherever other work shares the node
            w["nice"] = info["nice"]
        w["items"] += 1
        w["seconds"] = round(w["seconds"] + info["seconds"], 3)
        w["cpu_seconds"] = round(w["cpu_seconds"] + info.get("cpu_seconds", 0.0), 3)
        w["peak_rss_mb"] = round(max(w["peak_rss_mb"], info["peak_rss_mb"]), 1)
    return workers
