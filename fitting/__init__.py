"""fitting: recover material coefficients (Ci, Cs, Es) from images with optimistix."""

from ._fit import (
    STARTS as STARTS,
    Problem as Problem,
    fit as fit,
    make_problem as make_problem,
    solve as solve,
)
from ._params import KINDS as KINDS, Layout as Layout, make_layout as make_layout
from ._result import FitResult as FitResult
from ._solvers import SOLVERS as SOLVERS, make_solver as make_solver
from ._target import (
    Target as Target,
    TargetError as TargetError,
    load_target as load_target,
    make_target as make_target,
)

__version__ = "0.1.0"
