"""The neural SDE's body frame (NeuralSDE's frame, RigidBodyFrame, algo.networks.model_body_frame)."""

import math

import pytest
import torch
from tensordict import TensorDict

from sbrl.envs import make_system
from sbrl.envs.rigid_body import RigidBodyFrame, quat_multiply, quat_rotate
from sbrl.modules import NeuralSDE, NeuralSDEEnsemble
from sbrl.objectives import SDEModelLoss


def tilted_states(n, generator, tilt_low, tilt_high):
    """Rocket states in S with the attitude tilted by an angle in ``[tilt_low, tilt_high]`` about a random axis."""
    s = torch.zeros(n, 13)
    s[:, :3] = 4 * torch.rand(n, 3, generator=generator) - 2
    s[:, 3:6] = 4 * torch.rand(n, 3, generator=generator) - 2
    axis = torch.randn(n, 3, generator=generator)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = tilt_low + (tilt_high - tilt_low) * torch.rand(n, 1, generator=generator)
    s[:, 6:7], s[:, 7:10] = torch.cos(angle / 2), torch.sin(angle / 2) * axis
    s[:, 10:] = 2 * torch.rand(n, 3, generator=generator) - 1
    return s


def transitions(system, n, generator, tilt_low, tilt_high):
    """``n`` transitions of a 13-state ``system`` from tilted states under uniform actions, with its noise."""
    s = tilted_states(n, generator, tilt_low, tilt_high)
    a = system.action_low + (system.action_high - system.action_low) * torch.rand(n, system.action_dim, generator=generator)
    torch.manual_seed(int(torch.randint(0, 2**31, (1,), generator=generator)))
    return TensorDict({"observation": s, "action": a, ("next", "observation"): system.step(s, a)}, [n])


def test_the_frame_turns_the_velocity_block_and_reads_velocity_and_gravity_in_body_coordinates():
    frame = make_system("rocket").model_frame()
    s = tilted_states(64, torch.Generator().manual_seed(0), 0.0, math.pi)
    x = torch.randn(64, 13)
    body = frame.to_body(s, x)
    # only the velocity block turns, by R(q)^T, and to_world undoes it
    assert torch.equal(body[:, :3], x[:, :3]) and torch.equal(body[:, 6:], x[:, 6:])
    assert torch.allclose(quat_rotate(s[:, 6:10], body[:, 3:6]), x[:, 3:6], atol=1e-5)
    assert torch.allclose(frame.to_world(s, body), x, atol=1e-5)
    # leading member dimensions broadcast against the state's
    stacked = frame.to_world(s, torch.stack((body, body)))
    assert stacked.shape == (2, 64, 13) and torch.allclose(stacked[1], x, atol=1e-5)
    features = frame.features(s)
    assert features.shape == (64, 6)
    assert torch.allclose(quat_rotate(s[:, 6:10], features[:, :3]) * 10.0, s[:, 3:6], atol=1e-5)
    assert torch.allclose(quat_rotate(s[:, 6:10], features[:, 3:]), torch.tensor([-1.0, 0.0, 0.0]).expand(64, 3), atol=1e-5)
    # a turn about gravity's axis leaves gravity's body coordinates as they were
    yaw = torch.tensor([math.cos(0.4), math.sin(0.4), 0.0, 0.0])   # 0.8 rad about the rocket's height axis (x)
    turned = s.clone()
    turned[:, 6:10] = quat_multiply(yaw.expand(64, 4), s[:, 6:10])
    assert torch.allclose(frame.features(turned)[:, 3:], features[:, 3:], atol=1e-5)


def moved(system, s, shift, angle):
    """``s`` moved by ``shift`` and turned by ``angle`` about gravity's axis, with the quaternion that turn."""
    axis = system.model_frame().down
    turn = torch.cat((torch.tensor([math.cos(angle / 2)]), math.sin(angle / 2) * axis)).expand(*s.shape[:-1], 4)
    out = s.clone()
    out[..., :3] = quat_rotate(turn, s[..., :3]) + torch.as_tensor(shift)
    out[..., 3:6] = quat_rotate(turn, s[..., 3:6])
    out[..., 6:10] = quat_multiply(turn, s[..., 6:10])
    return out, turn


@pytest.mark.parametrize("name, members", [("rocket", 1), ("quadrotor", 3)])
def test_the_invariant_frame_gives_the_same_model_at_every_place_and_heading(name, members):
    system = make_system(name)
    frame = system.model_frame(invariant=True)
    assert frame.kept_coordinates == (10, 11, 12) and make_system(name).model_frame().kept_coordinates is None
    data = transitions(system, 256, torch.Generator().manual_seed(2), 0.0, 1.0)
    s, a, s2 = data["observation"], data["action"], data["next", "observation"]
    kwargs = dict(hidden=16, depth=1, drift_prior=system.kinematics, frame=frame, input_clip=None)
    sde = NeuralSDE(13, system.action_dim, **kwargs) if members == 1 else NeuralSDEEnsemble(13, system.action_dim, members=members, **kwargs)
    sde.fit_normalization(s, a, s2, dt=system.dt)
    assert sde.state_features == 3 + 6
    # the position and quaternion blocks turn too, and to_world undoes to_body
    x = torch.randn(256, 13)
    assert torch.allclose(frame.to_world(s, frame.to_body(s, x)), x, atol=1e-5)
    assert torch.allclose(quat_multiply(s[:, 6:10], frame.to_body(s, x)[:, 6:10]), x[:, 6:10], atol=1e-5)
    with torch.no_grad():
        other, turn = moved(system, s, [3.0, -2.0, 1.0], 0.9)
        f, g = sde.drift(s, a), sde.drift(other, a)
        # the drift is equivariant: its vector blocks turn with the body, its rates do not change
        assert torch.allclose(quat_rotate(turn, f[..., :3]), g[..., :3], atol=1e-4)
        assert torch.allclose(quat_rotate(turn, f[..., 3:6]), g[..., 3:6], atol=1e-4)
        assert torch.allclose(quat_multiply(turn, f[..., 6:10]), g[..., 6:10], atol=1e-4)
        assert torch.allclose(f[..., 10:], g[..., 10:], atol=1e-4)
        assert torch.allclose(sde.diffusion(s), sde.diffusion(other), atol=1e-5)
        # one diffusion per turning block: position, velocity, quaternion
        sigma = sde.diffusion(s)
        for block in ((0, 1, 2), (3, 4, 5), (6, 7, 8, 9)):
            assert torch.allclose(sigma[..., list(block)], sigma[..., block[:1]].expand(*sigma.shape[:-1], len(block)))
        # a turn about another axis is a new situation: the drift's rates change
        tilted, _ = moved(system, s, [0.0, 0.0, 0.0], 0.0)
        tilted[:, 6:10] = quat_multiply(torch.tensor([math.cos(0.45), 0.0, math.sin(0.45), 0.0]).expand(256, 4), s[:, 6:10])
        assert not torch.allclose(sde.drift(tilted, a)[..., 10:], f[..., 10:], atol=1e-3)
        sde.refit_state_normalization(3 * s + 1)
        assert torch.allclose(sde.drift(s, a), f, atol=1e-4)


def test_a_frame_with_bad_arguments_is_refused():
    with pytest.raises(ValueError, match="down=.*nonzero 3-vector"):
        RigidBodyFrame(down=[0.0, 0.0], velocity_scale=10.0)
    with pytest.raises(ValueError, match="down=.*nonzero 3-vector"):
        RigidBodyFrame(down=[0.0, 0.0, 0.0], velocity_scale=10.0)
    with pytest.raises(ValueError, match="velocity_scale=0.0 must be > 0"):
        RigidBodyFrame(down=[0.0, 0.0, -1.0], velocity_scale=0.0)
    with pytest.raises(TypeError, match="frame must have out_features, features, to_body and to_world"):
        NeuralSDE(13, 3, frame=object())
    assert make_system("sde2d").model_frame() is None and make_system("cartpole").model_frame() is None
    with pytest.raises(TypeError, match="invariant='yes' must be a bool"):
        RigidBodyFrame(down=[0.0, 0.0, -1.0], velocity_scale=10.0, invariant="yes")
    invariant = make_system("rocket").model_frame(invariant=True)
    with pytest.raises(ValueError, match=r"angles=\(0,\) and a frame that keeps only \(10, 11, 12\)"):
        NeuralSDE(13, 3, frame=invariant, angles=(0,))


@pytest.mark.parametrize("members", [1, 3])
def test_the_networks_drift_is_in_the_frame_and_the_ensemble_and_the_refit_keep_it(members):
    system = make_system("quadrotor")
    frame = system.model_frame()
    data = transitions(system, 512, torch.Generator().manual_seed(1), 0.0, 1.0)
    s, a, s2 = data["observation"], data["action"], data["next", "observation"]
    kwargs = dict(hidden=16, depth=1, drift_prior=system.kinematics, frame=frame, input_clip=None)  # no clamp: the refit keeps the function
    sde = NeuralSDE(13, 4, **kwargs) if members == 1 else NeuralSDEEnsemble(13, 4, members=members, **kwargs)
    sde.fit_normalization(s, a, s2, dt=0.1)
    # the output scale is fitted on the velocities in the frame: its mean is their body-frame mean
    body = frame.to_body(s, (s2 - s - system.kinematics(s) * 0.1) / 0.1)
    assert torch.allclose(sde.velocity_norm.mean, body.mean(0), atol=1e-4)
    assert sde.state_features == 13 + 6
    with torch.no_grad():
        drift = sde.drift(s, a)
        if members > 1:
            index = torch.arange(512) % members
            with sde.assigned(index):
                assigned = sde.drift(s, a)
            assert torch.equal(assigned, sde.member_drift(s, a)[index, torch.arange(512)])
        sde.refit_state_normalization(3 * s + 1)
        assert torch.allclose(sde.drift(s, a), drift, atol=1e-4)


def fitted_rocket_model(system, train, frame, least_squares=False, project=False):
    """The known answers' model: one network of width 64 with the kinematics prior and ``frame``, 300 Adam steps on ``train`` (seed 0), between two least squares of the linear path where asked, the likelihood on the projected step where asked."""
    torch.manual_seed(0)
    sde = NeuralSDE(13, 3, hidden=64, depth=2, drift_prior=system.kinematics, frame=frame)
    s, a, s2 = train["observation"], train["action"], train["next", "observation"]
    sde.fit_normalization(s, a, s2, system.dt, state_box=system.safety_spec.state_box(), action_box=(system.action_low, system.action_high))
    if least_squares:
        sde.fit_linear_path(s, a, s2, system.dt)
    loss = SDEModelLoss(sde, dt=system.dt, project=system.project if project else None)
    optimizer = torch.optim.Adam(sde.parameters(), 1e-3)
    for _ in range(300):
        batch = train[torch.randint(0, train.shape[0], (256,))]
        optimizer.zero_grad()
        loss(batch)["loss_model_nll"].backward()
        optimizer.step()
    if least_squares:
        sde.fit_linear_path(s, a, s2, system.dt)
    return loss


def test_the_body_frame_fits_the_rocket_several_times_closer_to_the_true_density():
    """Known answer: the same networks and steps on the rocket's transitions, with and without the body frame.

    The gap to the true density (the expected KL divergence on r and v) on fresh transitions of
    the training attitudes (tilts up to 0.5 rad) and of larger tilts (0.5-0.7 rad). Measured (one
    member, 300 steps): 4.76 and 12.6 nats without the frame, 0.97 and 3.96 with it; on three
    other seeds 7.4-7.8 and 11.6-12.5 without, 1.0-1.2 and 5.8-6.4 with.
    """
    system = make_system("rocket")
    generator = torch.Generator().manual_seed(0)
    train = transitions(system, 4096, generator, 0.0, 0.5)
    tests = [transitions(system, 1024, generator, 0.0, 0.5), transitions(system, 1024, generator, 0.5, 0.7)]
    gaps = {}
    for name, frame in (("plain", None), ("body", system.model_frame())):
        loss = fitted_rocket_model(system, train, frame)
        with torch.no_grad():
            gaps[name] = [
                float(system.nll_gap(loss.member_nll(d, coordinates=True).mean(0), d["observation"], d["action"], d["next", "observation"]).sum(-1).mean())
                for d in tests
            ]
    assert gaps["body"][0] < 0.4 * gaps["plain"][0], gaps
    assert gaps["body"][1] < 0.75 * gaps["plain"][1], gaps


def train_config(*overrides):
    from hydra import compose, initialize_config_dir

    from sbrl.train import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=["plots=false", "progress=false", *overrides])


def test_model_body_frame_reaches_the_model_and_a_system_without_one_is_rejected(tmp_path):
    from sbrl.train import build_run, check_train_config

    run, _ = build_run(train_config("env=rocket", "algo.networks.model_body_frame=true"), tmp_path / "a")
    assert isinstance(run.model_loss.sde.frame, RigidBodyFrame)
    plain, _ = build_run(train_config("env=rocket"), tmp_path / "b")
    assert plain.model_loss.sde.frame is None
    with pytest.raises(ValueError, match="model_body_frame=true, but the system 'cartpole' has no body frame"):
        build_run(train_config("env=cartpole", "algo.networks.model_body_frame=true"), tmp_path / "c")
    invariant, _ = build_run(train_config("env=rocket", "algo.networks.model_body_frame=true", "algo.networks.model_frame_invariant=true"), tmp_path / "d")
    assert invariant.model_loss.sde.frame.kept_coordinates == (10, 11, 12) and not run.model_loss.sde.frame.invariant
    with pytest.raises(ValueError, match="model_frame_invariant=true needs algo.networks.model_body_frame=true"):
        check_train_config(train_config("env=rocket", "algo.networks.model_frame_invariant=true"))
    actuated = ("env=rocket", "algo.networks.model_body_frame=true", "algo.networks.model_frame_invariant=true",
                "algo.networks.model_body_fixed_actuators=true", "algo.networks.model_project_likelihood=true")
    actuators, _ = build_run(train_config(*actuated, "algo.loop.model_linear_least_squares=true"), tmp_path / "e")
    assert actuators.model_loss.sde.frame.body_fixed_actuators and actuators.trainer.optimization_stepper.sizes.model_linear_least_squares
    for missing in ("algo.networks.model_frame_invariant=false", "algo.networks.model_project_likelihood=false"):
        with pytest.raises(ValueError, match="model_body_fixed_actuators=true needs algo.networks.model_frame_invariant=true"):
            check_train_config(train_config(*actuated, missing))


def test_the_invariant_frame_fits_the_rocket_as_well_where_it_has_never_been():
    """Known answer: trained at positions in [-2, 2]^3 and one range of headings, scored 6 m away and turned by 1.5 rad about gravity.

    The gap to the true density (r and v) and the NLL of the noise-free coordinates (q and w) on
    fresh transitions, for the body frame and the invariant frame (the same networks, 300 steps).
    Measured on seeds 0-2: the body frame 1.11-1.23 nats near and 5.0-8.0 far, with noise-free NLLs
    of -44.0 to -44.2 near and -13.9 to -17.4 far; the invariant frame 0.71-1.55 and -41.1 to -41.4,
    the same near and far.
    """
    system = make_system("rocket")
    generator = torch.Generator().manual_seed(0)
    train = transitions(system, 4096, generator, 0.0, 0.5)
    near = transitions(system, 1024, generator, 0.0, 0.5)
    far = near.clone()
    for key in ("observation", ("next", "observation")):
        far[key], _ = moved(system, near[key], [6.0, -6.0, 6.0], 1.5)
    free = [i for i in range(13) if i not in system.noisy_dims]
    scores = {}
    for name, frame in (("body", system.model_frame()), ("invariant", system.model_frame(invariant=True))):
        loss = fitted_rocket_model(system, train, frame)
        with torch.no_grad():
            scores[name] = []
            for d in (near, far):
                per = loss.member_nll(d, coordinates=True).mean(0)
                gap = system.nll_gap(per, d["observation"], d["action"], d["next", "observation"]).sum(-1).mean()
                scores[name].append((float(gap), float(per[..., free].sum(-1).mean())))
    (body_near, body_far), (inv_near, inv_far) = scores["body"], scores["invariant"]
    assert abs(inv_far[0] - inv_near[0]) < 0.01 and abs(inv_far[1] - inv_near[1]) < 0.05, scores
    assert inv_far[0] < 0.3 * body_far[0] and inv_far[1] < body_far[1] - 10.0, scores


def test_body_fixed_actuators_make_the_drift_linear_in_known_inputs_and_the_noise_the_same_everywhere():
    system = make_system("rocket")
    frame = system.model_frame(invariant=True, body_fixed_actuators=True)
    assert not frame.drift_network and frame.constant_diffusion and frame.fixed_coordinates == (6, 7, 8, 9)
    plain = system.model_frame(invariant=True)
    assert plain.drift_network and not plain.constant_diffusion and plain.fixed_coordinates == () and plain.linear_reads is None
    data = transitions(system, 512, torch.Generator().manual_seed(3), 0.0, 1.0)
    s, a, s2 = data["observation"], data["action"], data["next", "observation"]
    other = tilted_states(512, torch.Generator().manual_seed(4), 0.5, 1.5)   # other places, speeds and tilts
    fast = s.clone()
    fast[:, 10:] *= 3.0                                                       # rates three times the data's
    for members in (1, 3):
        kwargs = dict(hidden=16, depth=1, drift_prior=system.kinematics, frame=frame)
        sde = NeuralSDE(13, 3, **kwargs) if members == 1 else NeuralSDEEnsemble(13, 3, members=members, **kwargs)
        assert (sde.state_features, sde.network_features, sde.diffusion_features) == (15, 9, 1)
        # the weights the blocks do not read are zero: the rates' row reads neither the velocity nor gravity
        weight = sde.drift_skip.weight if members == 1 else sde.drift_skip.weight.transpose(-1, -2)
        assert bool((weight[..., 10:, 3:9] == 0).all()) and bool((weight[..., :6, :3] == 0).all()) and bool((weight[..., 10:, :3] != 0).all())
        sde.fit_normalization(s, a, s2, dt=system.dt)
        with torch.no_grad():
            drift = sde.member_drift if members > 1 else sde.drift
            # the attitude's drift is the kinematics prior's; the diffusion is the same at every state
            assert torch.allclose(drift(s, a)[..., 6:10], system.kinematics(s)[..., 6:10].expand_as(drift(s, a)[..., 6:10]), atol=1e-6)
            assert torch.allclose(sde.diffusion(other), sde.diffusion(s)[:1].expand(512, 13))
            same_rates = other.clone()
            same_rates[:, 10:] = s[:, 10:]
            assert torch.allclose(drift(same_rates, a)[..., 10:], drift(s, a)[..., 10:], atol=1e-5)
            # least squares recovers Euler's equations from the data: exact at three times the data's rates
            sde.fit_linear_path(s, a, s2, dt=system.dt)
            rates = drift(fast, a)[..., 10:]
            assert torch.allclose(rates, system.dynamics(fast, a)[:, 10:].expand_as(rates), atol=1e-3)
            f = sde.drift(s, a)
            sde.refit_state_normalization(3 * s + 1)
            assert torch.allclose(sde.drift(s, a), f, atol=1e-4)
        # a gradient step leaves the unread weights at zero
        loss = SDEModelLoss(sde, dt=system.dt)
        loss(data)["loss_model_nll"].backward()
        torch.optim.Adam(sde.parameters(), 1e-2).step()
        weight = sde.drift_skip.weight if members == 1 else sde.drift_skip.weight.transpose(-1, -2)
        assert bool((weight[..., 10:, 3:9] == 0).all())
    with pytest.raises(ValueError, match="body_fixed_actuators=True needs invariant=True"):
        system.model_frame(body_fixed_actuators=True)
    with pytest.raises(TypeError, match="body_fixed_actuators=1 must be a bool"):
        RigidBodyFrame(down=[0.0, 0.0, -1.0], velocity_scale=10.0, invariant=True, body_fixed_actuators=1)


def test_fit_linear_path_solves_an_affine_drift_exactly_for_every_member_and_rejects_an_unfitted_model():
    torch.manual_seed(0)
    s, a = torch.randn(512, 3), torch.randn(512, 2)
    s2 = s + 0.1 * (s @ torch.randn(3, 3) + a @ torch.randn(2, 3) + torch.tensor([1.0, -2.0, 0.5]))
    for sde in (NeuralSDE(3, 2, hidden=8, depth=1), NeuralSDEEnsemble(3, 2, members=3, hidden=8, depth=1)):
        with pytest.raises(RuntimeError, match="fit_linear_path needs a fitted normalisation"):
            sde.fit_linear_path(s, a, s2, dt=0.1)
        sde.fit_normalization(s, a, s2, dt=0.1)
        with torch.no_grad():
            for layer in (sde.drift_net[-1],):
                layer.weight.zero_()
                layer.bias.zero_()
            before = (s + 0.1 * sde.drift(s, a) - s2).abs().max()
            sde.fit_linear_path(s, a, s2, dt=0.1)
            members = sde.member_drift(s, a) if isinstance(sde, NeuralSDEEnsemble) else sde.drift(s, a)[None]
        assert before > 0.1 and float((s + 0.1 * members - s2).abs().max()) < 1e-4
    with pytest.raises(ValueError, match="dt"):
        sde.fit_linear_path(s, a, s2, dt=0.0)


def test_least_squares_and_body_fixed_actuators_fit_the_rocket_where_its_tilt_and_rates_are_new():
    """Known answer: trained at tilts up to 0.5 rad and rates up to 1 rad/s, scored at tilts of 0.5-1.2 rad and at rates 2.5 times as fast (300 steps).

    The gap to the true density (r and v) and the NLL of the rates (noise-free) on fresh
    transitions, the likelihood on the projected step. Measured on seeds 0-2 (near / new tilts /
    fast rates): the invariant frame by gradient steps alone, gaps 0.81-0.96 / 12.0-13.5 /
    0.87-1.07 nats and the rates' NLL -14.7 near, 15.4 to 20.3 at fast rates; with the linear
    path's least squares before and after, gaps 0.020-0.039 / 0.36-0.49 / 0.057-0.079, rates' NLL
    21.1 to 23.2 at fast rates; with body_fixed_actuators as well, gaps 0.013-0.081 / 0.091-0.124
    / 0.014-0.069 and the rates' NLL -24.9 to -26.9, the same near, tilted and fast (its floor,
    3 x log(1e-4 sqrt(0.1)) + const, is -28.3; 300 steps do not shrink the diffusion that far).
    """
    system = make_system("rocket")
    generator = torch.Generator().manual_seed(0)
    train = transitions(system, 4096, generator, 0.0, 0.5)
    near = transitions(system, 1024, generator, 0.0, 0.5)
    fast = near.clone()
    fast["observation"] = near["observation"] * torch.cat((torch.ones(10), torch.full((3,), 2.5)))
    fast["next", "observation"] = system.step(fast["observation"], fast["action"])
    tests = [near, transitions(system, 1024, generator, 0.5, 1.2), fast]
    scores = {}
    invariant, actuators = system.model_frame(invariant=True), system.model_frame(invariant=True, body_fixed_actuators=True)
    for name, frame, least_squares in (("gradient", invariant, False), ("least_squares", invariant, True), ("actuators", actuators, True)):
        loss = fitted_rocket_model(system, train, frame, least_squares, project=True)   # the likelihood of the loop's projected step
        with torch.no_grad():
            scores[name] = []
            for d in tests:
                per = loss.member_nll(d, coordinates=True).mean(0)
                gap = system.nll_gap(per, d["observation"], d["action"], d["next", "observation"]).sum(-1).mean()
                scores[name].append((round(float(gap), 3), round(float(per[..., 10:].sum(-1).mean()), 2)))
    gradient, least, actuated = scores["gradient"], scores["least_squares"], scores["actuators"]
    assert least[1][0] < 0.1 * gradient[1][0], scores
    assert all(gap < 0.15 for gap, _ in actuated), scores
    rates = [r for _, r in actuated]
    assert max(rates) - min(rates) < 0.01 and max(rates) < -24.0 and actuated[2][1] < least[2][1] - 30.0, scores
