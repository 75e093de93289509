"""Evaluate your own DBS controller offline: every registered estimator, bootstrap intervals, diagnostics and, on
request, the simulated truth (``dbsope evaluate``; docs/evaluate.md).

    import dbsope
    df = dbsope.evaluate("periodic:135", problem="frequency", data="paper:2400", estimators="is,fqe")

``core`` (the function), ``policies`` (``--policy`` specs, checks), ``sources`` (``--data``, support),
``intervals`` (bootstrap), ``cli`` (the subcommand). Nothing here imports torch until an estimator needs it.
"""

from dbsope.evaluation.core import COLUMNS, TRUTH_COLUMNS, evaluate, select_estimators
from dbsope.evaluation.policies import EvaluateInputError

__all__ = ["COLUMNS", "TRUTH_COLUMNS", "EvaluateInputError", "evaluate", "select_estimators"]
