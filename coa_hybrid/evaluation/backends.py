"""Where episodes run: in this process, in a pool of local processes, or as Ray tasks.

`imap_unordered(fn, jobs, backend=..., workers=..., address=...)` yields `fn(job)` for every job
as each finishes. `local` (the default) runs them in this process (one worker) or in a pool of
`workers` spawned processes; `ray` sends each job as one Ray task (one CPU each) to a local Ray
started with `workers` CPUs, or to the running cluster at `address` (whose nodes must have this
package installed, as `pip install -e '.[cluster]'` does here). Each job seeds everything it
draws from its own arguments, so a report is the same byte for byte whichever backend ran it.
"""

from __future__ import annotations

import multiprocessing as mp
from typing import Any, Callable, Iterable, Iterator

from coa_hybrid.constants import MAX_WORKERS
from coa_hybrid.errors import ConfigError, UserInputError

BACKENDS = ("local", "ray")


def check_backend(backend: str, address: str | None, workers: int) -> None:
    """A config's backend settings, or a ConfigError naming what is valid."""
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ConfigError("--address names a Ray cluster: it needs --backend ray")
    if not 1 <= workers <= MAX_WORKERS:
        raise ConfigError(f"--workers must be 1..{MAX_WORKERS} (this machine's cores), got {workers}")


def imap_unordered(fn: Callable[[Any], Any], jobs: Iterable[Any], *, backend: str = "local", workers: int = 1,
                   address: str | None = None) -> Iterator[Any]:
    """fn over the jobs, results in the order they finish; an interruption stops the workers."""
    jobs = list(jobs)
    if backend not in BACKENDS:
        raise UserInputError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if backend == "ray":
        yield from _ray(fn, jobs, workers, address)
        return
    workers = min(workers, len(jobs))  # never more processes than jobs
    if workers <= 1:
        yield from map(fn, jobs)
        return
    pool = mp.get_context("spawn").Pool(workers)
    try:
        yield from pool.imap_unordered(fn, jobs)
    except BaseException:
        pool.terminate()
        pool.join()
        raise
    pool.close()
    pool.join()


def _ray(fn: Callable[[Any], Any], jobs: list[Any], workers: int, address: str | None) -> Iterator[Any]:
    try:
        import ray
    except ImportError:
        raise UserInputError("--backend ray needs the [cluster] extra (pip install -e '.[cluster]')") from None
    if not ray.is_initialized():
        try:
            if address is None:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
        except ConnectionError as exc:
            raise UserInputError(f"cannot reach the Ray cluster at {address}: {exc}") from None
    def call(job):  # a plain function (Ray takes no builtins), fn itself sent by reference
        return fn(job)

    task = ray.remote(num_cpus=1, max_retries=0)(call)
    pending = [task.remote(job) for job in jobs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
