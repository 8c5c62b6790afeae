"""OOD suite: out-of-distribution control tasks from pixels.

Importing the package registers every ``OOD/<Task>-<Variant>-v0`` ID with Gymnasium.
"""
import os

# EGL is the only headless GL backend that works without a display; it must be chosen
# before mujoco is first imported (here and in every worker process).
os.environ.setdefault("MUJOCO_GL", "egl")
# Software Mesa rasterising on the calling thread: a process forked after it rendered can
# render too (its raster threads would not exist in the child); same CPU time per step.
os.environ.setdefault("LP_NUM_THREADS", "0")

from ood_suite.catalog import env_ids, train_id  # noqa: E402
from ood_suite.registration import register_all  # noqa: E402
from ood_suite.seeds import eval_seeds  # noqa: E402

register_all()

__all__ = ["env_ids", "eval_seeds", "train_id"]
__version__ = "0.2.0"
