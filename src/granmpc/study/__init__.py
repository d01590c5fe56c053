"""The paper's robot study (Section 4) and the user's own studies: one user of the core library.

Nothing in the core (``granmpc`` outside this package) imports it.  Modules: :mod:`.scenario`
(scenario files), :mod:`.paper` (tightening modes and the study's controllers), :mod:`.campaign`
(parallel, resumable Monte Carlo campaigns), :mod:`.results` (run records <-> Parquet),
:mod:`.outcomes` (what a run achieved), :mod:`.reproduce` (``granmpc reproduce``),
:mod:`.report`, :mod:`.figures`, :mod:`.tightening_report` (``granmpc sets``) and :mod:`.bench`.
"""
