"""The grid barrier of a 2-D system, synthesised by value iteration: its axes, its upper bound on the hitting probability, its supermartingale condition off the nodes, and its refusals."""

from __future__ import annotations

import pytest
import torch

from sbrl.control import LinearFeedback
from sbrl.envs import KnownModelEnv, make
from sbrl.modules import GaussianExpectation, GridBarrier
from sbrl.modules.grid_barrier import grid_axis
from sbrl.objectives.common import supermartingale_increase
from tensordict.nn import TensorDictModule

REFINE = ((-2.3, 0.5), (-0.5, 2.2), 0.02)  # where the runs of the policies below go, at 0.02


def _policy(system, gain):
    module = LinearFeedback([gain], [0.0, 0.0], [0.0], system.action_low, system.action_high)
    return TensorDictModule(module, in_keys=["observation"], out_keys=["action"])


@pytest.fixture(scope="module")
def real():
    return make("sde2d")


@pytest.fixture(scope="module")
def synthesised(real):
    """The barrier of the 95%-safe policy on sde2d's true step (grid 0.05, 0.02 where the runs go)."""
    policy = _policy(real.system, (1.0, 2.0))
    model = KnownModelEnv.from_env(real, seed=0)
    axes = GridBarrier.axes_for(real.safety_spec, 0.05, REFINE)
    barrier = GridBarrier.from_value_iteration(model, policy, axes, expectation=GaussianExpectation(max_points=16))
    return barrier, model, policy


def test_axes_carry_su_faces_and_the_refined_spacing(real):
    x1, x2 = GridBarrier.axes_for(real.safety_spec, 0.05, REFINE)
    for face in (-1.0, 0.0):
        assert bool((x1 == face).any())
    for face in (1.2, 1.7):
        assert bool((x2 == torch.tensor(face)).any())
    assert float(x1[0]) == -3.0 and float(x1[-1]) == 3.0
    inside = (x1 > -2.3) & (x1 < 0.5)
    assert float(x1[inside].diff().max()) <= 0.02 + 1e-6
    assert float(x1[x1 > 0.6].diff().max()) <= 0.05 + 1e-6
    assert float(x1.diff().min()) > 1e-6  # a face that falls near a node is merged, not doubled
    anisotropic = GridBarrier.axes_for(real.safety_spec, 0.05, ((-2.3, 0.5), (-0.5, 2.2), (0.01, 0.04)))
    assert float(anisotropic[0][(anisotropic[0] > -2.2) & (anisotropic[0] < 0.4)].diff().max()) <= 0.01 + 1e-6
    assert float(anisotropic[1][(anisotropic[1] > -0.4) & (anisotropic[1] < 2.1)].diff().max()) > 0.02


def test_the_synthesised_barrier_bounds_the_hitting_probability_from_above(real, synthesised):
    barrier, model, policy = synthesised
    assert barrier.synthesis["converged"] and barrier.synthesis["jump_cells"] > 0
    # the model's own probability of entering Su within the horizon, by Monte Carlo from three S0 states
    starts = torch.tensor([[-2.1, 0.0], [-2.0, 0.1], [-1.9, 0.0]])
    paths = 4000
    generator = torch.Generator().manual_seed(5)
    state = starts.repeat_interleave(paths, 0)
    hit = real.safety_spec.is_unsafe(state)
    for _ in range(real.system.horizon):
        mean, std = model.transition(state, policy.module(state))
        state = mean + std * torch.randn(mean.shape, generator=generator)
        hit |= real.safety_spec.is_unsafe(state)
    truth = hit.float().reshape(3, paths).mean(1)
    b = barrier.value(starts).squeeze(-1)
    assert bool((b >= truth - 3 * (truth * (1 - truth) / paths).sqrt()).all()), (b, truth)
    assert float(b.max()) < 0.35  # an upper bound, not the trivial one (truth ~0.06-0.11)
    assert float(barrier.value(torch.tensor([[-0.5, 1.5], [0.0, 1.2]])).min()) == 1.0  # pinned on Su, faces included


def test_the_synthesised_barrier_is_a_supermartingale_between_its_nodes(real, synthesised):
    barrier, model, policy = synthesised
    states = torch.rand(50_000, 2, generator=torch.Generator().manual_seed(0)) * 6 - 3
    expectation = GaussianExpectation(max_points=16)
    increase, _, outside = supermartingale_increase(barrier.value, model, policy, states, expectation)
    increase = increase.squeeze(-1)[outside]
    # measured 0.0030 at the worst of 50,000 uniform states, 1.5e-4 at the 99.9th percentile (5 x 3 stencil: 0.0037, 1.6e-4;
    # 3 x 3: 0.0048, 4.9e-4); the
    # bilinear interpolant of the exact node values (no raise) pays the jump of the hitting
    # probability across the states whose next step lands on Su's left face: 0.24 (see the README)
    assert float(increase.max()) < 0.01
    assert float(increase.quantile(0.999)) < 1e-3


def test_an_unsafe_policy_gets_a_barrier_near_one_on_s0(real):
    policy = _policy(real.system, (1.0, 1.0))
    model = KnownModelEnv.from_env(real, seed=0)
    barrier = GridBarrier.from_value_iteration(model, policy, GridBarrier.axes_for(real.safety_spec, 0.1), iterations=60)
    s0 = real.safety_spec.sample_initial(256, torch.Generator().manual_seed(0))
    assert float(barrier.value(s0).min()) > 0.99
    assert barrier.synthesis["iterations"] == 60 and not barrier.synthesis["converged"]


def test_grid_barrier_state_dict_round_trip_and_refusals(real, tmp_path):
    x = torch.linspace(-3, 3, 7)
    barrier = GridBarrier((x, x), torch.rand(7, 7), real.safety_spec.unsafe_set)
    other = GridBarrier((x, x), torch.zeros(7, 7), real.safety_spec.unsafe_set)
    torch.save(barrier.state_dict(), tmp_path / "grid.pt")
    other.load_state_dict(torch.load(tmp_path / "grid.pt", weights_only=True))
    s = torch.rand(9, 2) * 6 - 3
    assert torch.equal(other.value(s), barrier.value(s))
    with pytest.raises(ValueError, match="expected \\(7, 7\\)"):
        GridBarrier((x, x), torch.zeros(6, 7), real.safety_spec.unsafe_set)
    with pytest.raises(ValueError, match="strictly increasing"):
        GridBarrier((x.flip(0), x), torch.zeros(7, 7), real.safety_spec.unsafe_set)
    with pytest.raises(ValueError, match="2-D state spaces only"):
        GridBarrier.axes_for(make("rocket").safety_spec)
    model = KnownModelEnv.from_env(real, seed=0)
    policy = _policy(real.system, (1.0, 2.0))
    with pytest.raises(ValueError, match="stencil"):
        GridBarrier.from_value_iteration(model, policy, (x, x), stencil=(1, 3))
    with pytest.raises(ValueError, match="iterations"):
        GridBarrier.from_value_iteration(model, policy, (x, x), iterations=0)
    with pytest.raises(ValueError, match="spacing"):
        grid_axis(-1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="does not overlap"):
        grid_axis(-1.0, 1.0, 0.5, refine=(2.0, 3.0, 0.1))

