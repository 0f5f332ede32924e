"""Benchmark systems, their safety specs, and TorchRL/Gymnasium envs over them."""

from sbrl.envs.cartpole import Cartpole
from sbrl.envs.gym_env import GYM_IDS, SafeControlGymEnv, register_envs
from sbrl.envs.quadrotor import Quadrotor
from sbrl.envs.registry import SYSTEMS, make, make_system
from sbrl.envs.rocket import Rocket
from sbrl.envs.safe_control_env import SafeControlEnv
from sbrl.envs.safety_spec import NormReward, SafetySpec
from sbrl.envs.sde2d import SDE2D
from sbrl.envs.sde_model_env import KnownModelEnv, SDEModelEnv, SystemDynamics
from sbrl.envs.sets import Ball, Box, Point, Product, StateSet, UnitSphere
from sbrl.envs.system import ControlSystem

register_envs()

__all__ = [
    "Ball", "Box", "Cartpole", "ControlSystem", "GYM_IDS", "KnownModelEnv", "NormReward", "Point", "Product", "Quadrotor",
    "Rocket", "SDE2D", "SDEModelEnv", "SYSTEMS", "SafeControlEnv", "SafeControlGymEnv", "SafetySpec", "StateSet", "SystemDynamics",
    "UnitSphere", "make", "make_system", "register_envs",
]
