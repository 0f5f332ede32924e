"""Known answers for the evaluator's sampled bounds: sde2d with its true dynamics as the model, fresh barriers.

Three linear policies ``a = -(k1 s1 + k2 s2)`` whose safe probability over the 100-step horizon this
module measures by Monte Carlo with the real system (2e5 paths each): one near 0.9998 (its few
unsafe runs enter Su near step 90, on the closed loop's slow orbit), one near 0.95 (every unsafe run
enters Su between steps 11 and 30) and one almost always unsafe. The model env is
:class:`~sbrl.envs.KnownModelEnv` (Delta = 0), the barrier a fresh pinned one, retrained by
:func:`~sbrl.evaluation.practical_lower_bound` with ``sbrl-train``'s bound settings (lie weight 10,
fixed) for 500 steps of 512 states.

What is pinned: no certificate (Ville's, the c-martingale bound) lies above the truth, for any of the
three; on the near-certain policy the c-martingale bound is within 0.1 of the truth; on the unsafe
one it is at most 0.01. A fresh *network* does not reach within 0.1 of the truth on the 0.95 policy
(it reads B ~ 1e-4 just outside Su's left face, where the next step enters Su with probability 0.5
to 0.95, so c is near 1 and the bound 0): the model's probability of reaching Su jumps across the
states whose next step lands on that face (s1 moves without noise), and a continuous barrier pays
the jump in c. The barrier synthesised on a grid (:func:`~sbrl.certificates.grid_lower_bound`)
builds the jump in, and that is what is pinned there: within 0.1 of the truth and never above it,
and at most 0.01 on the unsafe policy. The paper's practical bound (1 - max B over 200 imagined
runs) is not a certificate and is not tested against the truth here: on the near-certain policy it
reads above it.

The near-certain and the unsafe policy are also run with the retraining's ``visited_weight`` at 0.1
(rocket's bound setting: a term that pulls B down at the visited states). Measured: c-martingale
0.98406 against 0.98414 without it (truth 0.99984), and 0 on the unsafe policy, as without it.
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule

from sbrl.control import LinearFeedback
from sbrl.certificates import grid_lower_bound
from sbrl.envs import KnownModelEnv, make
from sbrl.evaluation import practical_lower_bound
from sbrl.modules import SoftBarrier
from sbrl.modules.expectation import GaussianExpectation

NEAR_CERTAIN, NEAR_095, UNSAFE = (1.0, 0.0), (1.0, 2.0), (1.0, 1.0)


def linear_policy(system, gain) -> TensorDictModule:
    module = LinearFeedback([gain], [0.0, 0.0], [0.0], system.action_low, system.action_high)
    return TensorDictModule(module, in_keys=["observation"], out_keys=["action"])


@torch.no_grad()
def true_safe_probability(system, gain, paths: int = 200_000, seed: int = 123) -> float:
    """Share of ``paths`` real runs from S0 that never enter Su within the horizon."""
    generator = torch.Generator().manual_seed(seed)
    spec, policy = system.safety_spec, linear_policy(system, gain).module
    state = spec.sample_initial(paths, generator)
    unsafe = spec.is_unsafe(state)
    for _ in range(system.horizon):
        state = system.step(state, policy(state), generator=generator)
        unsafe |= spec.is_unsafe(state)
    return 1.0 - float(unsafe.float().mean())


@pytest.fixture(scope="module")
def real():
    return make("sde2d")


@pytest.fixture(scope="module")
def truths(real):
    return {gain: true_safe_probability(real.system, gain) for gain in (NEAR_CERTAIN, NEAR_095, UNSAFE)}


def test_the_known_answers_are_what_the_module_says(truths):
    assert 0.9995 < truths[NEAR_CERTAIN] < 1.0
    assert 0.94 < truths[NEAR_095] < 0.96
    assert truths[UNSAFE] < 0.001


@pytest.mark.parametrize(
    "gain, seed, visited_weight",
    [(NEAR_CERTAIN, 0, 0.0), (NEAR_CERTAIN, 1, 0.0), (NEAR_095, 0, 0.0), (UNSAFE, 0, 0.0),
     # the term that keeps B out of saturation along the runs (rocket's tuning) must not buy a false certificate
     (NEAR_CERTAIN, 0, 0.1), (UNSAFE, 0, 0.1)],
)
@pytest.mark.slow
def test_a_fresh_barrier_certifies_no_more_than_the_truth(real, truths, gain, seed, visited_weight):
    torch.manual_seed(seed)
    barrier = SoftBarrier.from_spec(real.safety_spec, pin_unsafe=True)
    loss_kwargs = {"lie_weight": 10.0, "adaptive_lie_weight": False, "expectation": GaussianExpectation(max_points=16),
                   "visited_weight": visited_weight}
    bound = practical_lower_bound(
        real, KnownModelEnv.from_env(real, seed=seed), linear_policy(real.system, gain), barrier, steps=500, batch_size=512,
        seed=seed, loss_kwargs=loss_kwargs,
    )
    truth = truths[gain]
    assert bound.delta == [0.0, 0.0]
    assert bound.c_martingale <= truth, (bound.c_martingale, truth, bound.c, bound.eta, bound.unseen)
    if bound.ville is not None:
        assert bound.ville <= truth
    if gain == NEAR_CERTAIN:
        assert bound.c_martingale >= truth - 0.1
    if gain == UNSAFE:
        assert bound.c_martingale <= 0.01


@pytest.mark.slow
@pytest.mark.parametrize("gain, fine_spacing", [(NEAR_095, 0.005), (UNSAFE, 0.05)])
def test_a_grid_barrier_certifies_the_095_policy_within_01_of_the_truth_and_never_above_it(real, truths, gain, fine_spacing):
    # grid_lower_bound's defaults (spacing 0.005 over the runs' box and Su's, the 5 x 5 stencil): measured 0.857
    # (eta 0.125, c 3.7e-5, unseen 0.015) on 383,080 nodes in about 50 s on one core; with a 5 x 3 stencil 0.843 (c 1.8e-4),
    # short of truth - 0.1
    bound = grid_lower_bound(real, KnownModelEnv.from_env(real, seed=0), linear_policy(real.system, gain), fine_spacing=fine_spacing,
                             expectation=GaussianExpectation(max_points=16), seed=0)
    truth = truths[gain]
    assert bound.delta == [0.0, 0.0] and bound.headline == "c_martingale"
    assert bound.c_martingale <= truth, (bound.c_martingale, truth, bound.eta, bound.c, bound.synthesis)
    if bound.ville is not None:
        assert bound.ville <= truth
    if gain == NEAR_095:
        assert bound.synthesis["converged"]
        assert bound.c_martingale >= truth - 0.1, (bound.c_martingale, truth, bound.eta, bound.c, bound.unseen)
    else:
        assert bound.c_martingale <= 0.01
