"""Runs of a campaign as Dask tasks: a ``LocalCluster`` started here, or an existing cluster by address.

Each run is one task (:func:`~granmpc.study.campaign.simulate_spec`) that returns the run's table; the
client writes the file (atomically, with its provenance), so the workers need no shared file system.
A worker that dies has its task rescheduled by the scheduler (Dask's ``allowed-failures``); a task
that keeps killing workers is reported as failed.  Dask's nanny starts every worker with one BLAS
thread (its ``pre-spawn-environ``), as the local executor's workers have.  Needs the extra
``granmpc[dask]`` (``dask[distributed]``).
"""

from __future__ import annotations

import traceback

from ..errors import ValidationError

__all__ = ["run_dask", "connect", "scheduler_address", "CONNECT_TIMEOUT"]


def _simulate_safe(simulate, spec):
    try:
        return spec, simulate(spec), None
    except Exception as exc:  # reported per run, the campaign goes on
        return spec, None, (f"{type(exc).__name__}: {exc}", traceback.format_exc())


#: seconds a scheduler has to answer a connection (a listener that accepts and never speaks Dask is refused then)
CONNECT_TIMEOUT = 10.0


def scheduler_address(scheduler: str) -> tuple[str, int]:
    """``(host, port)`` of a scheduler address ``tcp://host:port`` (``[::1]`` for an IPv6 host); a one-line error
    naming ``--scheduler`` for anything else."""
    from urllib.parse import urlsplit

    parts = urlsplit(scheduler) if isinstance(scheduler, str) else None
    try:
        port = parts.port if parts is not None else None
    except ValueError:
        port = None
    if parts is None or parts.scheme not in ("tcp", "tls") or not parts.hostname or port is None or port < 1:
        raise ValidationError(f"--scheduler must be 'local' or a scheduler address like tcp://host:8786; got"
                              f" {scheduler!r}")
    return parts.hostname, port


def _local_cluster(jobs: int):
    """A ``LocalCluster`` that serves nothing over HTTP: no dashboard, no HTTP routes, its HTTP servers on random
    loopback ports (none on 8787)."""
    import dask
    from dask.distributed import LocalCluster

    quiet = {"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}
    with dask.config.set(quiet):
        return LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                            scheduler_kwargs={"dashboard": False}, worker_dashboard_address="127.0.0.1:0")


def _client_within(address: str, seconds: float):
    """A ``Client`` on ``address``, or a one-line error when none answers within ``seconds`` (Dask's own timeout
    does not cover a listener that accepts and never answers)."""
    import threading

    from dask.distributed import Client

    out: dict = {}

    def connect_() -> None:
        try:
            out["client"] = Client(address, timeout=f"{seconds}s")
        except Exception as exc:  # reported below, in the caller's thread
            out["error"] = exc

    t = threading.Thread(target=connect_, daemon=True, name="granmpc-dask-connect")
    t.start()
    t.join(seconds + 2.0)
    if "client" in out:
        return out["client"]
    why = f"{type(out['error']).__name__}: {out['error']}" if "error" in out else f"no answer within {seconds:g} s"
    raise ValidationError(f"--scheduler: no Dask scheduler at {address} ({why})")


def connect(scheduler: str, jobs: int):
    """A ``Client``: on a new ``LocalCluster`` of ``jobs`` single-threaded worker processes (``"local"``), or
    on the scheduler at ``scheduler`` (``tcp://host:port``, checked, then probed: a closed port or a listener that
    does not answer Dask within :data:`CONNECT_TIMEOUT` is one line, not a hang).  Returns ``(client, cluster or
    None)``."""
    import socket

    try:
        from dask.distributed import Client
    except ImportError as exc:
        raise ValidationError("--scheduler needs Dask: pip install 'granmpc[dask]'") from exc
    if scheduler == "local":
        cluster = _local_cluster(jobs)
        return Client(cluster), cluster
    host, port = scheduler_address(scheduler)
    try:
        socket.create_connection((host, port), timeout=3.0).close()
    except OSError as exc:
        raise ValidationError(f"--scheduler: no Dask scheduler at {scheduler} ({exc.strerror or exc})") from None
    return _client_within(scheduler, CONNECT_TIMEOUT), None


def run_dask(todo, scheduler: str, jobs: int, record, simulate, write) -> None:
    """Execute ``todo`` ((spec, runs folder) pairs) on Dask: ``simulate(spec) -> frame`` in the workers,
    ``write(frame, spec, runs_dir)`` here; each finished run is booked by ``record(spec, error or None)``."""
    from dask.distributed import as_completed

    specs = [s for s, _ in todo]
    folder = {s.key: d for s, d in todo}
    client, cluster = connect(scheduler, jobs)
    try:
        futures = client.map(_simulate_safe, [simulate] * len(specs), specs, pure=False,
                             key=[f"granmpc-{s.key}" for s in specs])
        spec_of = {f.key: s for f, s in zip(futures, specs)}
        for f in as_completed(futures):
            try:
                spec, frame, err = f.result()
            except Exception as exc:  # KilledWorker: the task killed its workers too often
                record(spec_of[f.key], (f"{type(exc).__name__}: {exc}", traceback.format_exc()))
                continue
            if err is None:
                write(frame, spec, folder[spec.key])
            record(spec, err)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
