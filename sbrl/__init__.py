"""sbrl: TorchRL components for safe RL with generative-model-based soft barrier functions."""

from sbrl import envs
from sbrl.envs import make

__version__ = "0.1.0"
__all__ = ["envs", "make", "__version__"]
