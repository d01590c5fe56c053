"""The QP of one horizon (paper eq. (21)): :mod:`.layout` (columns, shifts, plans),
:mod:`.assemble` (cost, initial set, dynamics, projections, bounds), :mod:`.obstacles` (the
re-linearised obstacle rows) and :mod:`.problem` (:class:`HorizonQP`, which owns its back-end)."""

from ..horizon import SegmentPlan
from .layout import Layout
from .obstacles import ObstacleRows
from .problem import HorizonQP

__all__ = ["HorizonQP", "Layout", "SegmentPlan", "ObstacleRows"]
