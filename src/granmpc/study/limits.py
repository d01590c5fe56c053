"""Size limits of the commands' inputs: a one-line refusal before any work, each limit raisable on purpose.

A scenario or sweep file, or a command-line option, can ask for more than a machine can give (a 10⁹-run sweep, a
10⁵-step horizon, a 400-state model whose tube set takes minutes); without a limit the command would plan, allocate
or compute for minutes before failing, or never stop.  Each limit below has a default that admits every study this
project runs (horizons of N = 160 with Nl = 73, 20-state chains, the paper's 100 runs per method and its sweeps) and
an environment variable that raises it: ``GRANMPC_MAX_<NAME>`` (e.g. ``GRANMPC_MAX_RUNS=1000000``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from ..errors import ValidationError

__all__ = ["LIMITS", "Limit", "check", "limit", "nesting_depth", "check_nesting", "local_jobs"]


@dataclass(frozen=True)
class Limit:
    """A limit: its default, what it counts, and the environment variable that raises it."""

    name: str
    default: int
    what: str

    @property
    def variable(self) -> str:
        """The environment variable that sets it."""
        return f"GRANMPC_MAX_{self.name.upper()}"


LIMITS = {lim.name: lim for lim in (
    Limit("runs", 200_000, "runs in one campaign (all parts, grid points and methods together)"),
    Limit("grid_points", 10_000, "grid points of a sweep"),
    Limit("steps", 100_000, "closed-loop steps of one run"),
    Limit("horizon", 1_000, "prediction steps of one method's horizon (all segments together)"),
    Limit("states", 100, "states of a model"),
    Limit("obstacles", 100, "obstacles of a scenario"),
    Limit("nesting", 16, "levels of nested arrays and tables in a file"),
)}


def limit(name: str) -> int:
    """The limit ``name``: its environment variable where set (a positive integer), else its default."""
    lim = LIMITS[name]
    raw = os.environ.get(lim.variable)
    if raw is None:
        return lim.default
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value < 1:
        raise ValidationError(f"{lim.variable} must be a positive integer; got {raw!r}")
    return value


def check(name: str, value: int, where: str) -> None:
    """Refuse ``value`` at ``where`` (the key or option that asks for it) if it exceeds the limit ``name``."""
    top = limit(name)
    if value > top:
        lim = LIMITS[name]
        raise ValidationError(f"{where}: {value} exceeds the limit of {top} {lim.what}; raise it on purpose with"
                              f" {lim.variable}=N")


def nesting_depth(value, cap: int) -> int:
    """How deeply arrays and tables nest in ``value`` (a parsed TOML document), counted up to ``cap + 1``
    (iteratively: a document nested a million levels deep is no recursion error here)."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        v, d = stack.pop()
        if d > deepest:
            deepest = d
            if deepest > cap:
                return deepest
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list | tuple):
            stack.extend((x, d + 1) for x in v)
    return deepest


def check_nesting(value, where: str) -> None:
    """Refuse a document nested deeper than the ``nesting`` limit."""
    top = limit("nesting")
    depth = nesting_depth(value, top)
    if depth > top:
        check("nesting", depth, where)


def local_jobs(jobs: int | None, log=None) -> int:
    """Local worker processes: ``jobs`` (default all cores) capped at the cores, with a note when capped (more
    processes than cores only share them)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if jobs is None:
        return cores
    if jobs > cores:
        if log is not None:
            log(f"note: --jobs {jobs} capped at the {cores} cores of this machine")
        return cores
    return jobs
