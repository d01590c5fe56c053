"""The study engine: scenario files, resumable Monte Carlo campaigns on local processes or Dask, run records,
parameter sweeps, single episodes and their figures, for any linear system.

Nothing in the core (``granmpc`` outside this package and :mod:`granmpc.study.reproduction`) imports it, and it imports
nothing of the paper's reproduction (:mod:`granmpc.study.reproduction`), which is one study built on it.  Modules:
:mod:`.scenario` (scenario files), :mod:`.campaign` (campaigns of run specs, each naming its controller factory),
:mod:`.dask_executor`, :mod:`.results` (run records <-> Parquet), :mod:`.outcomes` (what a run achieved),
:mod:`.sweep` and :mod:`.sweep_data` (``granmpc sweep``), :mod:`.episode` (``granmpc run``), :mod:`.validate`
(``granmpc validate``), :mod:`.tightening_report` (``granmpc sets``) and :mod:`.plotting`.
"""
