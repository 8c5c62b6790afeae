"""OOD suite: out-of-distribution control tasks from pixels (importing registers the IDs)."""
from ood_suite.seeds import eval_seeds

__all__ = ["eval_seeds"]
__version__ = "0.1.0"
