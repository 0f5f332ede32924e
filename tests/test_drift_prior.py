"""The systems' kinematics and the neural SDE's drift prior (algo.networks.model_kinematics)."""

import pytest
import torch

from sbrl.envs import make, make_system
from sbrl.modules import NeuralSDE, NeuralSDEEnsemble

KINEMATIC = {"cartpole": [0, 1], "rocket": [0, 1, 2, 6, 7, 8, 9], "quadrotor": [0, 1, 2, 6, 7, 8, 9]}


def random_states(system, n, generator):
    return system.safety_spec.state_space.sample(n, generator=generator)


@pytest.mark.parametrize("name", sorted(KINEMATIC))
def test_kinematics_are_the_dynamics_on_the_kinematic_coordinates_and_zero_elsewhere(name):
    system = make_system(name)
    g = torch.Generator().manual_seed(0)
    states = random_states(system, 256, g)
    low, high = system.action_low, system.action_high
    actions = low + (high - low) * torch.rand(256, system.action_dim, generator=g)
    prior = system.kinematics(states)
    coords = KINEMATIC[name]
    rest = [i for i in range(system.state_dim) if i not in coords]
    torch.testing.assert_close(prior[:, coords], system.dynamics(states, actions)[:, coords])
    assert bool((prior[:, rest] == 0).all())


def test_sde2d_has_no_kinematics():
    assert make_system("sde2d").kinematics(torch.zeros(1, 2)) is None


@pytest.mark.parametrize("ensemble", [False, True])
def test_the_prior_reads_the_raw_state_beyond_the_clamp(ensemble):
    """Two states the clamp maps to the same network input differ in drift by exactly their prior."""
    system = make_system("rocket")
    torch.manual_seed(0)
    kind = dict(members=3) if ensemble else {}
    sde = (NeuralSDEEnsemble if ensemble else NeuralSDE)(13, 3, hidden=8, depth=1, drift_prior=system.kinematics, **kind)
    states = random_states(system, 64, torch.Generator().manual_seed(1))
    actions = torch.zeros(64, 3)
    sde.fit_normalization(states, actions, states + 0.1 * system.dynamics(states, actions), dt=0.1)
    far = states[:1].repeat(2, 1)                                     # one state, two velocities
    far[:, 3:6] = torch.tensor([[1000.0, 0.0, 0.0], [2000.0, 0.0, 0.0]])  # velocities hundreds of std out
    with torch.no_grad():
        drift = sde.member_drift(far, actions[:2]) if ensemble else sde.drift(far, actions[:2])
    gap = drift[..., 1, :] - drift[..., 0, :]
    assert gap[..., 0].allclose(torch.tensor(1000.0), atol=1e-2)     # r0_dot = v0, whatever the clamp
    without = NeuralSDE(13, 3, hidden=8, depth=1)
    without.fit_normalization(states, actions, states + 0.1 * system.dynamics(states, actions), dt=0.1)
    with torch.no_grad():
        clamped = without.drift(far, actions[:2])
    assert float(clamped[1, 0] - clamped[0, 0]) == 0.0                  # without it the clamp hides the velocity


def test_the_output_scale_is_fitted_on_what_the_prior_leaves():
    system = make_system("rocket")
    states = random_states(system, 512, torch.Generator().manual_seed(2))
    actions = torch.zeros(512, 3)
    following = states + 0.1 * system.dynamics(states, actions)
    with_prior = NeuralSDE(13, 3, hidden=8, depth=1, drift_prior=system.kinematics)
    with_prior.fit_normalization(states, actions, following, dt=0.1)
    plain = NeuralSDE(13, 3, hidden=8, depth=1)
    plain.fit_normalization(states, actions, following, dt=0.1)
    # the positions' increments are all kinematics: nothing is left for the networks there
    assert float(with_prior.velocity_norm.scale[:3].max()) < 1e-3 < float(plain.velocity_norm.scale[:3].min())
    assert float(with_prior.diffusion_scale[:3].max()) <= 2 * with_prior.diffusion_floor


def test_a_prior_that_is_not_callable_is_rejected():
    with pytest.raises(TypeError, match="drift_prior must be a callable"):
        NeuralSDE(2, 1, drift_prior=3.0)


def train_config(*overrides):
    from hydra import compose, initialize_config_dir

    from sbrl.train import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=["plots=false", "progress=false", *overrides])


def test_model_kinematics_on_a_system_without_them_is_rejected_before_training(tmp_path):
    from sbrl.train import build_run

    with pytest.raises(ValueError, match="model_kinematics=true, but the system 'sde2d' defines no kinematics"):
        build_run(train_config("env=sde2d", "algo.networks.model_kinematics=true"), tmp_path)


def test_model_kinematics_reaches_the_model(tmp_path):
    from sbrl.train import build_run

    run, _ = build_run(train_config("env=rocket", "algo.networks.model_kinematics=true", "algo.networks.model_project_likelihood=true"), tmp_path)
    s = torch.zeros(1, 13)
    s[0, 3], s[0, 6] = 2.0, 1.0
    assert float(run.model_loss.sde.drift_prior(s)[0, 0]) == 2.0
    # the likelihood scores the projected step, as the model env steps (the unit quaternion)
    assert run.model_loss.project is not None and run.model_loss.project == run.model_env.project
    plain, _ = build_run(train_config("env=rocket", "algo.networks.model_kinematics=false"), tmp_path)
    assert plain.model_loss.sde.drift_prior is None and plain.model_loss.project is None
    unprojected, _ = build_run(train_config("env=rocket", "algo.networks.model_kinematics=true"), tmp_path)   # the default
    assert unprojected.model_loss.project is None and unprojected.model_env.project is not None


def test_the_model_env_projects_its_states_as_the_system_does():
    from sbrl.control import reference_controller
    from sbrl.envs import SDEModelEnv

    real = make("rocket")
    system = real.system
    torch.manual_seed(0)
    sde = NeuralSDE(13, 3, hidden=8, depth=1, drift_prior=system.kinematics)
    starts = real.safety_spec.sample_initial(4)
    starts[:, 10:13] = 3.0                                               # fast rates
    norms = {}
    for project in (None, system.project):
        model = SDEModelEnv.from_env(real, sde, batch_size=None, seed=0, project=project)
        with torch.no_grad():
            td = model.imagine(reference_controller(real), starts, horizon=5)
            mean, _ = model.transition(starts, torch.zeros(4, 3))
        norms[project is None] = (td["next", "observation"][..., 6:10].norm(dim=-1), mean[:, 6:10].norm(dim=-1))
    assert bool(((norms[True][0] - 1).abs() > 0.01).all()) and bool(((norms[True][1] - 1).abs() > 0.01).all())
    torch.testing.assert_close(norms[False][0], torch.ones(4, 5))
    torch.testing.assert_close(norms[False][1], torch.ones(4))
    with pytest.raises(TypeError, match="project must be a callable"):
        SDEModelEnv.from_env(real, sde, project="quaternion")
