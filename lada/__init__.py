"""LaDA: Language-Grounded Decoupled Action Representation for Robotic Manipulation.

The library: ML, data and simulation. It never imports dvc, prefect or mlflow; metrics leave
through an injected ``log_fn``. Heavy modules (torch, open_clip, robosuite) are imported by the
submodules that need them, so ``import lada`` costs milliseconds.
"""

__version__ = "0.1.0"
