"""Black-box optimisers over a box: GP-UCB Bayesian optimisation and random search, optionally
with known constraints g(x) <= 0 and a feasible sampler (:class:`optim.Constraints`).

Knows nothing of the arm (imports nothing from ``arm26``).  See docs/optim.md.
"""

from optim.bo import BayesianOptimizer
from optim.constraints import Constraints
from optim.gp import GaussianProcess
from optim.random_search import RandomSearch

__all__ = ["BayesianOptimizer", "RandomSearch", "GaussianProcess", "Constraints"]
