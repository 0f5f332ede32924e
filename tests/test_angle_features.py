"""The neural SDE's angle features (NeuralSDE's angles, algo.networks.model_angle_features)."""

import math

import pytest
import torch

from sbrl.envs import make_system
from sbrl.modules import NeuralSDE, NeuralSDEEnsemble
from sbrl.objectives import SDEModelLoss

TURN = torch.tensor([0.0, 2 * math.pi, 0.0, 0.0])


def cartpole_transitions(n, generator, theta_low=-1.0, theta_high=1.0):
    system = make_system("cartpole")
    states = system.safety_spec.state_space.sample(n, generator=generator)
    states[:, 1] = theta_low + (theta_high - theta_low) * torch.rand(n, generator=generator)
    actions = 40 * torch.rand(n, 1, generator=generator) - 20
    return system, states, actions, system.step(states, actions, noise=False)


def build(angles, members, control_affine=True):
    kwargs = dict(hidden=16, depth=2, control_affine=control_affine, angles=angles)
    return NeuralSDE(4, 1, **kwargs) if members == 1 else NeuralSDEEnsemble(4, 1, members=members, **kwargs)


@pytest.mark.parametrize("members", [1, 3])
@pytest.mark.parametrize("control_affine", [True, False])
def test_the_model_is_periodic_in_its_angles_and_no_clamp_touches_them(members, control_affine):
    torch.manual_seed(0)
    _, states, actions, following = cartpole_transitions(256, torch.Generator().manual_seed(0))
    box = (torch.tensor([-3.0, -math.pi, -5, -5]), torch.tensor([3.0, math.pi, 5, 5]))
    drifts = {}
    for angles in ((1,), ()):
        sde = build(angles, members, control_affine)
        sde.fit_normalization(states, actions, following, dt=0.1, clamp_box=box)
        probe = states[:8].clone()
        probe[:, 1] = torch.linspace(-3.0, 3.0, 8)
        with torch.no_grad():
            drifts[angles] = [(sde.drift(p, actions[:8]), sde.diffusion(p)) for p in (probe, probe - TURN, probe + 2 * TURN)]
    for other in drifts[(1,)][1:]:
        torch.testing.assert_close(other[0], drifts[(1,)][0][0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(other[1], drifts[(1,)][0][1], atol=1e-5, rtol=1e-4)
    # without angles the clamp box maps theta - 2 pi and theta + 4 pi to the edges of [-pi, pi]: different models
    assert not torch.allclose(drifts[()][1][0], drifts[()][2][0], atol=1e-3)


def test_a_fitted_model_with_angles_carries_what_it_learned_upright_to_a_pole_that_swung_round():
    """Fitted on theta in [-1, 1] only, the model with angles predicts cartpole at theta - 2 pi as well as at theta; without, it cannot."""
    system, states, actions, following = cartpole_transitions(4096, torch.Generator().manual_seed(1))
    _, test_states, test_actions, _ = cartpole_transitions(512, torch.Generator().manual_seed(2), -0.8, 0.8)
    errors = {}
    for angles in ((1,), ()):
        torch.manual_seed(0)
        sde = NeuralSDE(4, 1, hidden=64, depth=2, drift_prior=system.kinematics, deterministic=True, angles=angles)
        sde.fit_normalization(states, actions, following, dt=0.1)
        optimizer = torch.optim.Adam(sde.parameters(), lr=3e-3)
        for _ in range(400):
            optimizer.zero_grad()
            torch.nn.functional.mse_loss(sde.drift(states, actions), (following - states) / 0.1).backward()
            optimizer.step()
        with torch.no_grad():
            for shift in (0.0, -1.0):
                s = test_states + shift * TURN
                truth = (system.step(s, test_actions, noise=False) - s)[:, 2:] / 0.1
                errors[angles, shift] = float((sde.drift(s, test_actions)[:, 2:] - truth).abs().mean())
    assert errors[(1,), 0.0] < 0.5 and errors[(), 0.0] < 0.5, errors                     # both fit the data (accelerations up to 20)
    assert errors[(1,), -1.0] == pytest.approx(errors[(1,), 0.0], abs=1e-4), errors       # the turn changes nothing
    assert errors[(), -1.0] > 5 * errors[(1,), -1.0], errors                             # the raw angle extrapolates


@pytest.mark.parametrize("members", [1, 3])
def test_refitting_the_state_normalisation_keeps_a_model_with_angles(members):
    torch.manual_seed(0)
    _, states, actions, following = cartpole_transitions(256, torch.Generator().manual_seed(3))
    sde = build((1,), members)
    sde.fit_normalization(states, actions, following, dt=0.1)
    with torch.no_grad():
        before = sde.drift(states[:32], actions[:32]), sde.diffusion(states[:32])
        sde.refit_state_normalization(torch.cat([states, 3 * states + 1]))
        torch.testing.assert_close(sde.drift(states[:32], actions[:32]), before[0], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(sde.diffusion(states[:32]), before[1], atol=1e-5, rtol=1e-4)


def test_a_model_with_angles_round_trips_through_its_state_dict(tmp_path):
    torch.manual_seed(0)
    _, states, actions, following = cartpole_transitions(64, torch.Generator().manual_seed(4))
    sde = NeuralSDE(4, 1, hidden=8, depth=1, angles=(1,))
    SDEModelLoss(sde, dt=0.1)
    sde.fit_normalization(states, actions, following, dt=0.1)
    torch.save(sde.state_dict(), tmp_path / "model.pt")
    copy = NeuralSDE(4, 1, hidden=8, depth=1, angles=(1,))
    copy.load_state_dict(torch.load(tmp_path / "model.pt", weights_only=True))
    with torch.no_grad():
        torch.testing.assert_close(copy.drift(states, actions), sde.drift(states, actions))
    with pytest.raises(RuntimeError, match="size mismatch"):  # a model without the angles reads one input fewer
        NeuralSDE(4, 1, hidden=8, depth=1).load_state_dict(torch.load(tmp_path / "model.pt", weights_only=True))


@pytest.mark.parametrize("angles, message", [((4,), "state indices in \\[0, 4\\)"), ((1, 1), "distinct"), ((0.5,), "integer"),
                                             (3, "sequence of state indices")])
def test_bad_angles_are_rejected_with_the_value(angles, message):
    with pytest.raises((ValueError, TypeError), match=message):
        NeuralSDE(4, 1, angles=angles)


def test_cartpole_names_theta_as_its_angle_and_the_others_none():
    assert make_system("cartpole").angle_coordinates == (1,)
    assert all(make_system(name).angle_coordinates == () for name in ("sde2d", "rocket", "quadrotor"))


def train_config(*overrides):
    from hydra import compose, initialize_config_dir

    from sbrl.train import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=["plots=false", "progress=false", *overrides])


def test_model_angle_features_reach_the_model_and_a_system_without_angles_is_rejected(tmp_path):
    from sbrl.train import build_run

    run, _ = build_run(train_config("env=cartpole", "algo.networks.model_angle_features=true"), tmp_path / "a")
    assert run.model_loss.sde.angles == (1,)
    plain, _ = build_run(train_config("env=cartpole"), tmp_path / "b")
    assert plain.model_loss.sde.angles == ()
    with pytest.raises(ValueError, match="model_angle_features=true, but the system 'sde2d' has no angle coordinates"):
        build_run(train_config("env=sde2d", "algo.networks.model_angle_features=true"), tmp_path / "c")
