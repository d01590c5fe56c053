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

__all__ = ["run_dask", "connect"]


def _simulate_safe(simulate, spec):
    try:
        return spec, simulate(spec), None
    except Exception as exc:  # reported per run, the campaign goes on
        return spec, None, (f"{type(exc).__name__}: {exc}", traceback.format_exc())


def connect(scheduler: str, jobs: int):
    """A ``Client``: on a new ``LocalCluster`` of ``jobs`` single-threaded worker processes (``"local"``), or
    on the scheduler at ``scheduler`` (``tcp://host:port``).  Returns ``(client, cluster or None)``."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as exc:
        raise ValidationError("--scheduler needs Dask: pip install 'granmpc[dask]'") from exc
    if scheduler == "local":
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None)
        return Client(cluster), cluster
    if "://" not in scheduler:
        raise ValidationError(f"--scheduler must be 'local' or a scheduler address like tcp://host:8786; got"
                              f" {scheduler!r}")
    try:
        return Client(scheduler, timeout="10s"), None
    except OSError as exc:
        raise ValidationError(f"--scheduler: no Dask scheduler at {scheduler} ({exc})") from None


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
