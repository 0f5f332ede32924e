"""sbrl: TorchRL components for safe RL with generative-model-based soft barrier functions."""

from sbrl import envs
from sbrl.envs import make

__version__ = "0.1.0"
__all__ = ["envs", "load_env", "load_policy", "make", "__version__"]


def __getattr__(name: str):
    """``sbrl.load_policy`` and ``sbrl.load_env`` (:mod:`sbrl.runs`), imported on first use: they need the trainers."""
    if name in ("load_env", "load_policy"):
        from sbrl import runs

        return getattr(runs, name)
    raise AttributeError(f"module 'sbrl' has no attribute {name!r}")
