"""The rotor-layout design optimiser of the paper (Sec. IV), reproduced and fast.

* :mod:`cobot.design.problem` -- ``p_i``, ``q_i`` and their analytic Jacobians;
  :func:`~cobot.design.problem.evaluate_layout` for any layout.
* :mod:`cobot.design.orbits` -- spin-sign orbits (14) and symmetry classes (8).
* :mod:`cobot.design.optimise` -- the epigraph minimax solver and batched screening.
* :mod:`cobot.design.nbi` -- shadow minima, the NBI scan, :func:`~cobot.design.nbi.pareto_front`.
* :mod:`cobot.design.plot` -- the paper's figure; :mod:`cobot.design.cli` -- ``cobot design``.

See docs/design.md.
"""

from cobot.design.nbi import (
    PAPER_SHADOW,
    PAPER_TABLE,
    Design,
    Front,
    FrontPoint,
    FrontSettings,
    NBILine,
    Shadow,
    hypervolume,
    pareto_front,
)
from cobot.design.orbits import rotation_orbits, spin_classes
from cobot.design.problem import DesignProblem, SpinLayout, evaluate_layout

__all__ = [
    "PAPER_SHADOW",
    "PAPER_TABLE",
    "Design",
    "DesignProblem",
    "Front",
    "FrontPoint",
    "FrontSettings",
    "NBILine",
    "Shadow",
    "SpinLayout",
    "evaluate_layout",
    "hypervolume",
    "pareto_front",
    "rotation_orbits",
    "spin_classes",
]
