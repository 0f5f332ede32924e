"""The generality suite's systems (benchmarks/generality_systems.py): valid ControlSystems whose hand-written controllers are safe."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from generality_systems import REFERENCES  # noqa: E402

from sbrl.envs import SafeControlEnv  # noqa: E402
from sbrl.evaluation import evaluate_policy  # noqa: E402


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_each_reference_controller_is_safe_and_in_bounds(name):
    cls, controller = REFERENCES[name]
    system = cls()
    env = SafeControlEnv(system, batch_size=8, seed=0)
    td = env.rollout(env.horizon, controller(system), break_when_any_done=False)
    assert bool(((td["action"] >= system.action_low) & (td["action"] <= system.action_high)).all())
    result = evaluate_policy(env, controller(system), episodes=500, seed=0)
    assert result.safe_rate >= 0.999, f"{name}'s controller is {result.safe_rate:.3f} safe: the suite's bar must be a safe controller"
