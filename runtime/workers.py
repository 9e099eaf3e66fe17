"""The one job layer: run a function over a list of items inline, on spawn worker processes, or on Ray.

Evaluation, the ablation tables, `mimir world dataset`, the calibration table, the OpenScene converter and the
score-head rollouts all hand their per-episode (per-log) work to a `Runner`; nothing else in the project starts a
worker pool. Three workers, chosen by `--worker`:

- `sequential`: in this process, one item after the other (the initializer runs here once);
- `process` (default): a `concurrent.futures.ProcessPoolExecutor` on the spawn context. A worker that is killed
  (out of memory, a segfault) breaks the pool with `BrokenProcessPool` instead of hanging it as
  `multiprocessing.Pool` does; the items that were running then are charged one attempt and every lost item is
  resubmitted to a fresh pool, at most `retries` times per item;
- `ray`: Ray tasks (one CPU each) on a local Ray started in this process, or on a running cluster named by
  `--ray-address` (`auto`, `host:port`, `ray://host:port`). Ray retries tasks whose worker or node died
  (`max_retries`).

An exception raised by the function itself is not retried (it would raise again): the run stops with a
`JobFailed` naming the item and the cause, as it does when an item used up its retries. Results carry no trace
of the worker: callers aggregate them in item order, so the three workers give the same bytes.

Loopback only: the Ray this module starts binds 127.0.0.1 only (node address 127.0.0.1, which makes Ray put every
gRPC server on loopback), with no dashboard and no usage statistics. Ray replaces a given node address of
127.0.0.1 by the machine's routable address unless `RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0` (Ray's switch for
single-machine Ray), which the local start sets; a started Ray whose node is not 127.0.0.1 is shut down and
refused. A non-loopback cluster is only ever the
user's explicit `--ray-address`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from typing import Any

WORKERS = ("sequential", "process", "ray")
DEFAULT_WORKER = "process"
DEFAULT_RETRIES = 2
LOOPBACK = "127.0.0.1"
# usage statistics off for every Ray this project starts or joins; the local start also gets LOCAL_ENV
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}
# the first: without it Ray turns a node address of 127.0.0.1 into this machine's routable address (and binds
# that); the second: Ray runs its workers at nice 15 by default, which on a machine shared with other work leaves
# them a fraction of the CPU that the process worker's children (the caller's priority) get
LOCAL_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_worker_niceness": "0"}
RAY_INSTALL_HINT = "pip install 'mimir-runtime[ray]' (or pip install 'ray>=2.40')"
_REAP_WAIT_S = 2.0  # for a dead worker's exit code, so its death reason can name the signal
_POLL_S = 0.2


class JobError(RuntimeError):
    """A run that cannot go on; the message is one line (the command prints it as it is)."""


class JobFailed(JobError):
    """An item failed for good: its own exception, or its worker died more often than the retries allow."""


class WorkerSetupError(JobError):
    """The worker cannot start: ray missing, a bad --ray-address, a Ray that is not loopback-only."""


@dataclass
class WorkerOptions:
    """How to run: which worker, how many processes (local), which Ray cluster, how many retries per item."""

    worker: str = DEFAULT_WORKER
    workers: int = 2
    ray_address: str | None = None
    retries: int = DEFAULT_RETRIES

    def __post_init__(self) -> None:
        if self.worker not in WORKERS:
            raise ValueError(f"--worker must be one of {', '.join(WORKERS)}, got {self.worker!r}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if self.ray_address and self.worker != "ray":
            raise ValueError(f"--ray-address {self.ray_address} needs --worker ray (got --worker {self.worker})")


@dataclass
class RunInfo:
    """What a report records about how it was run (the only part of a report that may differ by worker)."""

    worker: str
    workers: int
    nodes: int = 1
    wall_s: float = 0.0
    items: int = 0
    resubmitted: int = 0
    ray_address: str | None = None
    dead_workers: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def add_worker_arguments(parser: argparse.ArgumentParser, workers_default: int | None = None,
                         workers_help: str = "worker processes (process worker), CPUs of a local Ray") -> None:
    """--worker, --ray-address and (unless workers_default is None) --workers, the same on every command."""
    parser.add_argument("--worker", choices=WORKERS, default=DEFAULT_WORKER,
                        help="sequential (this process), process (spawn workers, default) or ray (Ray tasks; "
                        "needs the [ray] extra)")
    parser.add_argument("--ray-address", default=None,
                        help="ray: join this cluster (auto, host:port or ray://host:port) instead of starting a "
                        "local loopback-only Ray")
    if workers_default is not None:
        parser.add_argument("--workers", type=int, default=workers_default, help=workers_help)


def options_from_args(args: argparse.Namespace, workers: int | None = None) -> WorkerOptions:
    """WorkerOptions of a parsed command line (commands without --worker get the process worker)."""
    return WorkerOptions(worker=getattr(args, "worker", DEFAULT_WORKER),
                         workers=int(workers if workers is not None else getattr(args, "workers", 1)),
                         ray_address=getattr(args, "ray_address", None) or None)


def _signal_text(code: int | None) -> str:
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"killed by {name}" + (" (out of memory?)" if -code == signal.SIGKILL else "")
    return f"exit code {code}"


# ------------------------------------------------------------------------------------------------ the runner
class Runner:
    """Runs `fn` over items with the chosen worker; `info` says how, once a run has finished."""

    def __init__(self, options: WorkerOptions, initializer: Callable[[], None] | None = None,
                 label: Callable[[Any], str] | None = None) -> None:
        self.options = options
        self.initializer = initializer
        self.label = label or _default_label
        self.info = RunInfo(worker=options.worker, workers=options.workers)

    def map_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """(position, result) of every item as each finishes; raises JobFailed for an item that cannot finish."""
        items = list(items)
        self.info = RunInfo(worker=self.options.worker, workers=self.options.workers, items=len(items),
                            ray_address=self.options.ray_address)
        t0 = time.perf_counter()
        try:
            if self.options.worker == "ray":
                yield from self._ray(fn, items)
            elif self.options.worker == "sequential" or self.options.workers <= 1 or len(items) <= 1:
                self.info.worker, self.info.workers = "sequential", 1
                yield from self._sequential(fn, items)
            else:
                yield from self._process(fn, items)
        finally:
            self.info.wall_s = time.perf_counter() - t0

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """Results in item order (a finished item waits for the ones before it)."""
        ready: dict[int, Any] = {}
        nxt = 0
        for pos, res in self.map_unordered(fn, items):
            ready[pos] = res
            while nxt in ready:
                yield ready.pop(nxt)
                nxt += 1

    def _fail(self, item: Any, cause: str) -> JobFailed:
        return JobFailed(f"{self.label(item)} failed: {cause}")

    # -------------------------------------------------------------------------------------------- sequential
    def _sequential(self, fn: Callable[[Any], Any], items: list[Any]) -> Iterator[tuple[int, Any]]:
        if self.initializer is not None:
            self.initializer()
        for pos, item in enumerate(items):
            try:
                res = fn(item)
            except JobError:
                raise
            except Exception as exc:  # noqa: BLE001 - named with its item, one line
                raise self._fail(item, f"{type(exc).__name__}: {exc}") from exc
            yield pos, res

    # -------------------------------------------------------------------------------------------- process
    def _process(self, fn: Callable[[Any], Any], items: list[Any]) -> Iterator[tuple[int, Any]]:
        attempts = [0] * len(items)
        todo = list(range(len(items)))
        while todo:
            lost: list[int] = []
            running: set[int] = set()
            procs: dict[int, Any] = {}
            ex = ProcessPoolExecutor(max_workers=min(self.options.workers, len(todo)),
                                     mp_context=mp.get_context("spawn"), initializer=self.initializer)
            ok = False
            try:
                futs: dict[Future, int] = {ex.submit(fn, items[p]): p for p in todo}
                procs.update(getattr(ex, "_processes", None) or {})  # every worker, also one that dies at once
                left = set(futs)
                while left:
                    done, left = wait(left, timeout=_POLL_S, return_when=FIRST_COMPLETED)
                    # which items are on a worker and which processes serve them, as seen before a breakage: a
                    # breakage ends every future at once, so the last poll before it names the suspects
                    if not any(isinstance(f.exception(), BrokenProcessPool) for f in done):
                        running = {futs[f] for f in left if f.running()}
                        procs.update(getattr(ex, "_processes", None) or {})
                    for f in sorted(done, key=lambda f: futs[f]):
                        p = futs[f]
                        exc = f.exception()
                        if exc is None:
                            yield p, f.result()
                        elif isinstance(exc, BrokenProcessPool):
                            lost.append(p)
                        else:
                            raise self._fail(items[p], f"{type(exc).__name__}: {exc}") from exc
                ok = True
            finally:
                if not ok or lost:
                    _kill_pool(ex)
                ex.shutdown(wait=ok and not lost, cancel_futures=True)
            if not lost:
                return
            # a worker's exit code can still be unread here under load: the pool's own thread reaps it, and while
            # that thread holds the status but has not stored it, our join finds no child and returns at once
            deadline = time.monotonic() + _REAP_WAIT_S
            for proc in procs.values():
                while proc.exitcode is None and time.monotonic() < deadline:
                    proc.join(timeout=0.05)
                    if proc.exitcode is None:
                        time.sleep(0.01)
            # the pool ends the other workers with SIGTERM once one has died: name the one that died first
            ended = sorted(((pid, proc.exitcode) for pid, proc in procs.items() if proc.exitcode not in (None, 0)),
                           key=lambda pe: pe[1] == -signal.SIGTERM)
            dead = [f"pid {pid} {_signal_text(code)}" for pid, code in ended]
            self.info.dead_workers += dead
            cause = "its worker process died" + (f" ({', '.join(dead)})" if dead else "")
            suspects = [p for p in lost if p in running] or lost
            for p in suspects:
                attempts[p] += 1
                if attempts[p] > self.options.retries:
                    raise self._fail(items[p], f"{cause}, {attempts[p]} times (retries {self.options.retries})")
            self.info.resubmitted += len(lost)
            todo = sorted(lost)

    # -------------------------------------------------------------------------------------------- ray
    def _ray(self, fn: Callable[[Any], Any], items: list[Any]) -> Iterator[tuple[int, Any]]:
        ray = import_ray()
        started = connect_ray(ray, self.options)
        try:
            self.info.nodes = len([n for n in ray.nodes() if n.get("Alive")])
            self.info.workers = int(ray.cluster_resources().get("CPU", 0))
            task = ray.remote(num_cpus=1, max_retries=self.options.retries, retry_exceptions=False)(_ray_call)
            refs = {task.remote(fn, self.initializer, item): p for p, item in enumerate(items)}
            try:
                while refs:
                    done, _ = ray.wait(list(refs), num_returns=1)
                    for ref in done:
                        p = refs.pop(ref)
                        try:
                            res = ray.get(ref)
                        except ray.exceptions.RayTaskError as exc:  # the function raised: its own cause
                            cause = getattr(exc, "cause", None) or exc
                            raise self._fail(items[p], f"{type(cause).__name__}: {_first_line(cause)}") from None
                        except ray.exceptions.RayError as exc:  # worker or node lost beyond max_retries
                            raise self._fail(items[p], f"{type(exc).__name__} after {self.options.retries} "
                                             f"retries: {_first_line(exc)}") from None
                        yield p, _writable(res)
            finally:
                for ref in refs:
                    ray.cancel(ref, force=True)
        finally:
            ray.shutdown()
            self.info.ray_address = None if started else self.options.ray_address


def _default_label(item: Any) -> str:
    if isinstance(item, dict):
        parts = [f"{k} {item[k]}" for k in ("scenario", "seed", "episode", "path") if item.get(k) is not None]
        if parts:
            return "item " + ", ".join(parts)
        if "index" in item:
            return f"item {item['index']}"
    return f"item {item!r}"[:120]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[-1][:300] if text else type(exc).__name__


def _writable(x: Any) -> Any:
    """A Ray result as the other workers return it: numpy arrays that Ray maps read-only from its object store
    are copied, so callers may write into them (the dataset writer numbers the samples of an episode in place)."""
    if isinstance(x, dict):
        return {k: _writable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_writable(v) for v in x]
    flags = getattr(x, "flags", None)
    if flags is not None and not getattr(flags, "writeable", True):
        return x.copy()
    return x


def _kill_pool(ex: ProcessPoolExecutor) -> None:
    """End the pool's worker processes (ours, by pid) so that a failed run does not wait for their items."""
    for proc in list((getattr(ex, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.kill()
            proc.join(5)


# ------------------------------------------------------------------------------------------------ ray
_initialized: set[int] = set()


def _ray_call(fn: Callable[[Any], Any], initializer: Callable[[], None] | None, item: Any) -> Any:
    """A Ray task: the initializer once per worker process (as a pool's initializer), then fn(item)."""
    if initializer is not None and id(initializer) not in _initialized:
        initializer()
        _initialized.add(id(initializer))
    return fn(item)


def import_ray() -> Any:
    """The ray module with the project's environment set (usage statistics off, loopback node address)."""
    for k, v in RAY_ENV.items():
        os.environ.setdefault(k, v)
    try:
        import ray
    except ImportError:
        raise WorkerSetupError(f"--worker ray needs the [ray] extra (ray is not installed): {RAY_INSTALL_HINT}"
                               ) from None
    return ray


def _check_reachable(address: str) -> None:
    """One TCP connect to host:port of --ray-address (bounded), so a wrong address fails in seconds, in one line."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise WorkerSetupError(f"--ray-address {address!r}: expected auto, host:port or ray://host:port")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise WorkerSetupError(f"--ray-address {address}: nothing answers there ({exc.strerror or exc}); start the "
                               "cluster (docs/performance.md, 'Workers') or pass its head's address") from None


def connect_ray(ray: Any, options: WorkerOptions) -> bool:
    """Join --ray-address, or start a local loopback-only Ray of `workers` CPUs; True when started here."""
    import logging

    if ray.is_initialized():
        ray.shutdown()
    quiet = {"log_to_driver": False, "configure_logging": True, "logging_level": logging.WARNING}
    if options.ray_address:
        if options.ray_address != "auto":
            _check_reachable(options.ray_address)
        try:
            ray.init(address=options.ray_address, **quiet)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise WorkerSetupError(f"--ray-address {options.ray_address}: cannot join the cluster "
                                   f"({_first_line(exc)}); check the address (`ray status` on the head)") from None
        return False
    from ray._private import ray_constants

    # LOCAL_ENV is read once, when ray is imported: set the flag it controls, and the variable for the processes
    # this start spawns; both go back afterwards, so a later --ray-address run joins as a routable driver
    saved_flag, saved_env = ray_constants.ENABLE_RAY_CLUSTER, {k: os.environ.get(k) for k in LOCAL_ENV}
    ray_constants.ENABLE_RAY_CLUSTER = False
    os.environ.update(LOCAL_ENV)
    try:
        ray.init(address="local", num_cpus=options.workers, _node_ip_address=LOOPBACK, include_dashboard=False,
                 **quiet)  # fmt: skip
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    addresses = {n.get("NodeManagerAddress") for n in ray.nodes()}
    if addresses != {LOOPBACK}:
        ray.shutdown()
        raise WorkerSetupError(f"the local Ray came up on {sorted(addresses)}, not {LOOPBACK} only; refusing to "
                               f"run (is {', '.join(f'{k}={v}' for k, v in LOCAL_ENV.items())} overridden?)")
    return True


__all__ = ["WORKERS", "DEFAULT_WORKER", "RAY_ENV", "JobError", "JobFailed", "WorkerSetupError", "WorkerOptions",
           "RunInfo", "Runner", "add_worker_arguments", "options_from_args", "import_ray", "connect_ray"]
