"""The optimisation home of hydrojax: solvers as optax-style ``init``/``update`` pairs and one
driver.

- ``minimise(fun, x0, *, cfg, ...) -> Solution``: the driver (``tuning.solvers.minimise``) of
  every method, with the stopping tests (``Stopped``), checkpoints and Ctrl-C;
- ``lbfgs``: the hand L-BFGS with backtracking and rejection of diverged trials (the default;
  why not ``optax.lbfgs``: its module doc); ``adam``: optax's Adam with the same rejection;
- ``es``: random search and a (μ/μ_w, λ)-ES with CSA over a batched loss (``EsConfig``);
- ``lm``: Levenberg-Marquardt over residual/Jacobian-block callbacks (an ``lm.Problem``, run by
  ``minimise`` with an ``LMConfig``: identify's fits);
- ``value_and_grad``: the one jit-compiled value+gradient (``tuning.grad``; mode 'rev' by default).

A gradient solver's pair: ``init(x, f, g, *, cfg, unflatten) -> state`` at the flat point x (d,)
with loss f and gradient g (d,); ``update(state, evaluate, *, cfg, unflatten, log) -> (state,
Step)`` with ``evaluate(x) -> Trial``; ``state_arrays``/``from_arrays`` for checkpoints.

Note: ``tuning.solvers.minimise`` names the function here (the package attribute); the module is
``sys.modules['tuning.solvers.minimise']``.
"""

from tuning.grad import value_and_grad
from tuning.solvers import adam, checkpoint, es, lbfgs, lm
from tuning.solvers.checkpoint import CheckpointError
from tuning.solvers.es import batched
from tuning.solvers.minimise import minimise
from tuning.solvers.options import METHODS, MODES, SEARCHES, EsConfig, LMConfig, OptConfig
from tuning.solvers.solution import Solution, Step, Stopped, Trial, progress_line

__all__ = ["minimise", "Solution", "Stopped", "OptConfig", "EsConfig", "LMConfig", "CheckpointError", "value_and_grad",
           "batched", "progress_line", "Step", "Trial", "METHODS", "MODES", "SEARCHES",
           "lbfgs", "adam", "es", "lm", "checkpoint"]
