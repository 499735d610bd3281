"""fitting: recover material coefficients (Ci, Cs, Es) from images with optimistix."""

from ._batch import (
    BatchResult as BatchResult,
    default_mesh as default_mesh,
    fit_batch as fit_batch,
    fit_joint as fit_joint,
    stack_problems as stack_problems,
)
from ._fit import (
    STARTS as STARTS,
    Problem as Problem,
    fit as fit,
    make_problem as make_problem,
    solve as solve,
)
from ._goodness import Goodness as Goodness
from ._params import ES_RANGE as ES_RANGE, KINDS as KINDS, Layout as Layout, make_layout as make_layout
from ._result import SHORT as SHORT, FitResult as FitResult
from ._solvers import SOLVERS as SOLVERS, make_solver as make_solver
from ._target import (
    Target as Target,
    TargetError as TargetError,
    load_target as load_target,
    make_target as make_target,
)
from ._texture import TextureFit as TextureFit, fit_texture as fit_texture

__version__ = "0.1.0"
