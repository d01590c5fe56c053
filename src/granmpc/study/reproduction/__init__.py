"""The paper's simulation study (Section 4), built on the study engine :mod:`granmpc.study`.

The engine knows nothing of this package; this package uses the engine's scenarios, campaigns, results and
sweeps and adds what is the paper's: its tightening modes and controllers (:mod:`.paper`), the study's settings
(:mod:`.config`), the robot's outcomes (:mod:`.outcomes`: did it overtake, did it stop before the box),
``granmpc reproduce`` (:mod:`.reproduce`), its report (:mod:`.report`) and figures (:mod:`.figures`), the
benchmark ``granmpc bench`` (:mod:`.bench`, with the generated chain systems of :mod:`.chain`) and the global
checks of the side choice (:mod:`.side_check`) and of the hand-over (:mod:`.handover_check`).
"""
