"""dbsope: reproducible companion to Gao et al., "Offline Policy Evaluation for Learning-based Deep Brain
Stimulation Controllers" (ICCPS 2022)."""

__version__ = "0.2.0"


def __getattr__(name: str) -> object:
    """``dbsope.evaluate`` (``dbsope.evaluation.core.evaluate``), imported on first use so ``import dbsope`` stays
    light (no torch)."""
    if name == "evaluate":
        from dbsope.evaluation import evaluate

        return evaluate
    raise AttributeError(f"module 'dbsope' has no attribute {name!r}")
