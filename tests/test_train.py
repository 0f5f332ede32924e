"""sbrl-train: the Hydra app of Algorithm 1 (short smoke configurations; full runs live in benchmarks/)."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from conftest import SHORT_RUN
from sbrl.trainers.checkpointing import load_checkpoint
from sbrl.trainers import TrainingDivergedError
from sbrl.train import CONFIG_DIR, run_training

# a run of a few seconds: 2 iterations of 8 trajectories, a small model, the short phases of conftest.SHORT_RUN, no plots
TINY = ["env.iterations=2", "env.real.batch_size=8", "algo.networks.model_hidden=32", *SHORT_RUN, "plots=false"]


def train_config(*overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=TINY + list(overrides))


def without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in ("timing", "config")}


def test_default_config_trains_sde2d_with_the_soft_barrier():
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train")
    assert cfg.env.real.name == "sde2d" and cfg.algo.name == "soft_barrier" and cfg.logger._target_.endswith("CSVLogger")
    assert cfg.final.episodes == 500 and cfg.selection.rule == "imagined"


def test_a_tuning_file_refines_the_run_settings_and_the_command_line_still_wins():
    """conf/tuning/<algo>_<env>.yaml comes after train.yaml in the defaults list: rocket's tuning sets the selection rule."""
    def composed(*overrides):
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
            return compose("train", overrides=list(overrides))

    rocket = composed("env=rocket")
    assert rocket.selection.rule == "imagined_last_model" and rocket.env.iterations == 24
    assert rocket.algo.networks.model_kinematics and rocket.algo.networks.model_hidden == 256
    assert composed("env=rocket", "selection.rule=best").selection.rule == "best"
    # the tuning is the soft barrier's: the baselines on rocket keep train.yaml's rule, and their
    # budget follows the env's iterations (20x the soft barrier's 24 batches)
    baseline = composed("env=rocket", "algo=ppo")
    assert baseline.selection.rule == "imagined" and baseline.algo.iterations == 20 * 24
    assert composed("env=rocket", "algo=ppo", "env.iterations=3").algo.iterations == 60


def test_smoke_run_writes_metrics_logs_checkpoint_and_plots(tmp_path):
    metrics = run_training(train_config("plots=true"), tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    # every real step that shapes the result: 2 batches of 8 runs; the default rule compares imagined evaluations, so the
    # 2 real evaluations of 20 runs only monitor and do not count
    assert saved["selection"]["rule"] == "imagined" and [c["iteration"] for c in saved["selection"]["compared"]] == [0, 1]
    assert saved["real_env_steps"] == 2 * 8 * 100 == metrics["real_env_steps"]
    assert saved["real_env_steps_detail"]["training"] == 1600 and [e["real_env_steps"] for e in saved["evaluations"]] == [800, 1600]
    assert saved["training_safety"]["episodes"] == 16 and len(saved["training_safety"]["per_batch"]) == 2
    assert {"collection", "model", "barrier", "policy", "evaluation", "final_measurement"} <= set(saved["timing"]["phases"])
    assert 0 <= saved["safe_rate"] <= 1 and saved["safe_rate_ci"][0] <= saved["safe_rate"] <= saved["safe_rate_ci"][1]
    assert {"practical", "c_martingale", "delta", "valid"} <= set(saved["bound"])
    # the headline is the sound bound, not the paper's practical one (which can exceed the truth)
    assert saved["bound"]["headline"] == "c_martingale" and saved["headline_bound"] == saved["bound"]["c_martingale"]
    assert saved["config"]["env"]["real"]["name"] == "sde2d" and saved["timing"]["train_seconds"] > 0
    for name in ("trajectories.png", "barrier.png", "curves.png"):
        assert (tmp_path / name).stat().st_size > 1000
    csvs = {p.name for p in (tmp_path / "logs").rglob("*.csv")}
    assert {"safe_rate.csv", "eta_hat.csv", "nll.csv", "imagined_return.csv"} <= csvs
    state = load_checkpoint(tmp_path / "checkpoint.pt")  # weights_only
    assert state["trainer"]["collected_frames"] == 1600
    assert state["trainer"]["modules"]["replay"]["size"] == 1600
    stepper = state["trainer"]["modules"]["optimization_stepper"]
    assert stepper["iteration"] == 2 and "lie_weight" in stepper["barrier_loss"]
    assert stepper["policy_optimizer"]["state"], "the optimiser's moments are saved"


def test_the_known_model_mode_trains_without_a_model_phase_and_measures_delta_zero(tmp_path):
    # the tuning's three random batches would leave this 2-iteration run no policy batch (refused, see below)
    # an ensemble tuning's disagreement penalty is 0 on the one exact model (not refused as on one NeuralSDE)
    metrics = run_training(train_config("algo.model=known", "env=rocket", "plots=false", "selection.rule=best", "algo.init_random_batches=0",
                                        "algo.networks.model_members=5", "algo.policy.disagreement_weight=1"), tmp_path)
    assert max(metrics["bound"]["delta"]) == 0.0 and "model" not in metrics["timing"]["phases"]
    # selection.rule=best chooses among the real evaluations: 2 batches of 8 runs and 2 evaluations of 20 runs, 40 steps each
    assert metrics["real_env_steps"] == 2 * 8 * 40 + 2 * 20 * 40 and [e["real_env_steps"] for e in metrics["evaluations"]] == [1120, 2240]
    assert not metrics["model_diagnostics"], "no model/* values are logged without a model phase"
    assert "model_loss" not in load_checkpoint(tmp_path / "checkpoint.pt")["trainer"]["modules"]["optimization_stepper"]


def test_the_grid_barrier_bound_is_reported_on_a_2d_system_with_its_synthesis(tmp_path):
    from sbrl.train import format_summary

    metrics = run_training(train_config("algo.bound.grid_barrier_spacing=0.05", "plots=true"), tmp_path)
    assert (tmp_path / "grid_barrier.png").stat().st_size > 1000  # its level sets beside the network's
    grid = metrics["grid_barrier_bound"]
    assert grid["headline"] == "c_martingale" and grid["delta"] == metrics["bound"]["delta"]
    assert {"iterations", "residual", "nodes", "jump_cells", "converged"} <= set(grid["synthesis"]) and grid["synthesis"]["iterations"] >= 1
    assert grid["synthesis"]["nodes"] >= 121 * 121 and 0.0 <= grid["c_martingale"] <= 1.0  # 0.05 over S
    assert "c_martingale" in grid["valid"] and "grid barrier c-martingale" in format_summary(metrics)
    assert json.loads((tmp_path / "metrics.json").read_text())["grid_barrier_bound"]["synthesis"] == grid["synthesis"]
    # the grid's size is known only once the final policy's runs are: a grid too large is a null with its reason, not a lost run
    small = run_training(train_config("algo.bound.grid_barrier_spacing=0.1", "algo.bound.grid_barrier_max_nodes=100", "plots=false"),
                         tmp_path / "small")
    assert "more than max_nodes=100" in small["grid_barrier_bound"]["null"] and small["bound"] == metrics["bound"]
    assert "null: the grid has" in format_summary(small)


def test_the_reference_controller_runs_through_the_app_without_data(tmp_path):
    def reference_config(*overrides):
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
            return compose("train", overrides=["algo=reference", "final.episodes=50", "progress=false", "plots=false", *overrides])

    metrics = run_training(reference_config(), tmp_path)
    assert metrics["real_env_steps"] == 0 and metrics["iterations"] == 0 and metrics["selection"]["rule"] == "last"
    assert metrics["safe_rate"] == 1.0 and metrics["return_mean"] > -70  # the sde2d LQR of sbrl.control
    with pytest.raises(ValueError, match="no controller for system"):
        run_training(reference_config("env.real.system=sbrl.envs.SDE2D", "env.real.name=mine"), tmp_path / "own")


def test_same_seed_gives_the_same_metrics_and_another_seed_does_not(tmp_path):
    a = run_training(train_config("seed=3"), tmp_path / "a")
    b = run_training(train_config("seed=3"), tmp_path / "b")
    c = run_training(train_config("seed=4"), tmp_path / "c")
    assert without_timing(a) == without_timing(b)
    assert without_timing(a) != without_timing(c)


def test_rerunning_a_finished_directory_reports_the_same_metrics(tmp_path):
    first = run_training(train_config(), tmp_path)
    again = run_training(train_config(), tmp_path)
    assert without_timing(first) == without_timing(again)


def _train_command(run_dir: Path, *overrides) -> list[str]:
    return [sys.executable, "-m", "sbrl.train", f"hydra.run.dir={run_dir}", *TINY, "env.iterations=4", *overrides]


@pytest.mark.slow
def test_a_killed_run_resumes_and_ends_with_the_uninterrupted_metrics(tmp_path):
    killed, straight = tmp_path / "killed", tmp_path / "straight"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(_train_command(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (killed / "checkpoint.pt").exists():
        assert proc.poll() is None, "the run ended before its first checkpoint"
        assert time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "metrics.json").exists(), "the run was killed mid-way"
    done = load_checkpoint(killed / "checkpoint.pt")["trainer"]["collected_frames"]
    assert 0 < done < 4 * 800
    resumed = subprocess.run(_train_command(killed), env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from" in resumed.stdout
    run_training(train_config("env.iterations=4"), straight)  # the same run uninterrupted (in this process: same metrics)
    a = json.loads((killed / "metrics.json").read_text())
    b = json.loads((straight / "metrics.json").read_text())
    assert without_timing(a) == without_timing(b)


def _multirun(tmp_path: Path, *overrides) -> None:
    cmd = [sys.executable, "-m", "sbrl.train", "-m", f"hydra.sweep.dir={tmp_path}", *overrides, *TINY,
           "env.iterations=1", "algo.bound.steps=5"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]


@pytest.mark.slow
def test_multirun_through_the_joblib_launcher_runs_two_seeded_jobs(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    _multirun(tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1")
    found = sorted(tmp_path.rglob("metrics.json"))
    assert len(found) == 2 and len({p.parent for p in found}) == 2
    assert sorted(json.loads(p.read_text())["seed"] for p in found) == [0, 1]
    # sbrl-table reads the sweep directory
    from sbrl.table import main as table_main

    assert table_main([str(tmp_path), "--png", str(tmp_path / "eff.png")]) == 0
    assert (tmp_path / "eff.png").is_file()


@pytest.mark.slow
def test_optuna_sweep_maximises_the_returned_objective_over_the_eta_weight(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")
    _multirun(tmp_path, "hydra/sweeper=optuna", "hydra.sweeper.n_trials=2", "hydra.sweeper.direction=maximize",
              "hydra.sweeper.sampler.seed=0", "algo.policy.eta_weight=interval(0.1,1.0)")
    trials = sorted(tmp_path.rglob("metrics.json"))
    assert len(trials) == 2
    weights = [json.loads(p.read_text())["config"]["algo"]["policy"]["eta_weight"] for p in trials]
    assert all(0.1 <= w <= 1.0 for w in weights) and weights[0] != weights[1]
    best = OmegaConf.load(tmp_path / "optimization_results.yaml")
    assert best.best_params["algo.policy.eta_weight"] in weights


@pytest.mark.parametrize(
    "override, message",
    [
        ("env=pendulum", "pendulum"),
        ("env.real.name=pendulum", "env.real.name='pendulum' is unknown"),
        ("env.iterations=0", "env.iterations=0 is invalid"),
        ("evaluation.every=5", "evaluation.every=5 is larger than env.iterations=2"),
        ("selection.rule=luckiest", "selection.rule='luckiest' is unknown"),
        ("algo.loop.replay_share=0.9", "state_space_share \\+ replay_share"),
        ("algo.loop.model_lr=-1", "model_lr"),
        ("device=gpu7", "device='gpu7' is invalid"),
        ("seed=-1", "seed=-1 is invalid"),
        ("threads=0", "threads=0 is invalid"),
        ("+algo.bound.loss.lie_wieght=3", r"algo.bound.loss has unknown key\(s\) \['lie_wieght'\]"),
        ("algo.barrier.lie_wieght=3", "lie_wieght"),
        ("algo.loop.model_lr_decay=2", "model_lr_decay"),
        ("algo.model=oracle", "algo.model='oracle' is unknown"),
        ("algo.loop.model_data=most", "model_data='most' is unknown"),
        ("algo.bound.state_space_share=2", "algo.bound.state_space_share=2"),
        ("algo.bound.lr_schedule=linear", r"algo.bound.lr_schedule=.linear. is unknown; choose one of constant, cosine"),
        ("algo.init_random_batches=-1", "algo.init_random_batches=-1 is invalid"),
        ("algo.init_random_batches=3", "algo.init_random_batches=3 leaves no batch for the policy within env.iterations=2"),
        ("algo.guide.clearance=-1", "algo.guide.clearance=-1.0 is invalid"),
        ("algo.guide.guess=random", "algo.guide.guess='random' is unknown"),
        ("algo.guide.distil_on=dreams", "algo.guide.distil_on='dreams' is unknown"),
        ("algo.bound.grid_barrier_spacing=-0.1", "algo.bound.grid_barrier_spacing=-0.1 is invalid"),
        ("algo.bound.grid_barrier_max_nodes=0", "algo.bound.grid_barrier_max_nodes"),
    ],
)
def test_impossible_config_is_rejected_before_training(tmp_path, override, message):
    from hydra.errors import HydraException

    with pytest.raises((ValueError, HydraException), match=message):
        run_training(train_config(override), tmp_path)
    assert not (tmp_path / "checkpoint.pt").exists()


@pytest.mark.parametrize("threads", [1, 2])
def test_threads_hold_while_the_run_trains_and_are_given_back_after(tmp_path, monkeypatch, threads):
    import sbrl.train

    seen = []
    monkeypatch.setattr(sbrl.train, "_train_and_report", lambda cfg, run_dir, final: seen.append((torch.get_num_threads(), final)) or {})
    before = torch.get_num_threads()
    torch.set_num_threads(3 - threads)       # the other count, so that the run's own setting shows
    try:
        run_training(train_config(f"threads={threads}"), tmp_path)
        run_training(train_config(f"threads={threads}", "final.threads=1"), tmp_path)
        # training on the run's threads; the final measurement on torch's default (every core) unless final.threads says
        assert seen == [(threads, 3 - threads), (threads, 1)] and torch.get_num_threads() == 3 - threads
    finally:
        torch.set_num_threads(before)


def test_imagined_last_model_rule_rescores_every_iteration_and_reports_the_best(tmp_path):
    metrics = run_training(train_config("selection.rule=imagined_last_model"), tmp_path)
    selection = metrics["selection"]
    assert [r["iteration"] for r in selection["rescored"]] == [0, 1] and metrics["real_env_steps"] == 1600
    best = max(selection["rescored"], key=lambda r: (r["safe_rate"] >= 0.999, r["safe_rate"] if r["safe_rate"] < 0.999 else 0, r["return_mean"]))
    assert selection["iteration"] == best["iteration"]


def test_the_cartpole_swing_preset_composes_into_a_valid_guide():
    from sbrl.trainers.algorithms.soft_barrier import guide_config

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=["env=cartpole", "algo.model=known", "+guide=cartpole_swing"])
    guide = guide_config(cfg.algo)
    assert guide.iterations == [0] and guide.clearance == 0.6 and guide.bounded_states == [2, 3]
    assert cfg.env.iterations == 4 and cfg.algo.loop.policy_lr == 1e-4


def test_the_learned_cartpole_swing_preset_composes_into_a_valid_distillation_on_real_and_imagined_runs():
    from sbrl.trainers.algorithms.soft_barrier import SoftBarrierAlgorithm, guide_config

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=["env=cartpole", "+guide=cartpole_swing_learned"])
    guide = guide_config(cfg.algo)
    assert guide.distil_on == "both" and guide.tracks_real and guide.replans == 2 and guide.iterations == [0] and cfg.algo.model == "learned"
    assert cfg.env.iterations == len(guide.label_noise) + 1 and cfg.selection.rule == "last"
    # the settings that balanced seeds 0, 1 and 2 (README): one tracker's labels, held from the plan's first arrival
    assert (guide.hold_within, guide.hold_start, guide.fit_gains, guide.relabel_real, guide.imagined_runs) == (0.1, "first", "refitted", True, "safe")
    assert cfg.algo.loop.model_nll_beta == 0.5
    assert guide.barrier_rests and cfg.algo.networks.barrier_pin_unsafe   # the barrier of the data-only bound
    SoftBarrierAlgorithm.check(cfg)


def test_real_distillation_schedules_are_checked_against_the_run():
    from sbrl.trainers.algorithms.soft_barrier import check_real_distillation
    from sbrl.trainers.guide_phase import GuideConfig

    two = dict(distil_on="real", label_noise=[0.0, 0.1])
    check_real_distillation(GuideConfig(iterations=[0, 3], **two), iterations=6)
    with pytest.raises(ValueError, match="the next plan can come at iteration 3 at the earliest"):
        check_real_distillation(GuideConfig(iterations=[0, 2], **two), iterations=6)
    with pytest.raises(ValueError, match="raise env.iterations to at least 6"):
        check_real_distillation(GuideConfig(iterations=[0, 3], **two), iterations=5)
    with pytest.raises(ValueError, match="up to algo.guide.replans=1 more, so the next plan can come at iteration 4"):
        check_real_distillation(GuideConfig(iterations=[0, 3], replans=1, **two), iterations=6)
    check_real_distillation(GuideConfig(iterations=[0, 4], replans=1, **two), iterations=7)  # a replan of the last plan only shortens it


def test_with_real_distillation_the_collector_runs_the_tracker_and_the_policy_is_fitted_to_it(tmp_path):
    import csv

    from sbrl.envs import make

    cfg = train_config("env.iterations=3", "algo.guide.iterations=[0]", "algo.guide.distil_on=real", "algo.guide.label_noise=[0.0]",
                       "algo.guide.clearance=0.3", "algo.guide.maxiter=20", "algo.guide.episodes=50", "algo.guide.fit_steps=200",
                       "algo.guide.fit_batch_size=256")
    metrics = run_training(cfg, tmp_path)
    scalars = next((tmp_path / "logs").glob("*")) / "scalars" / "guide"
    with open(scalars / "labelled_states.csv") as f:
        (step, labelled), = list(csv.reader(f))
    per_batch = cfg.env.real.batch_size * make("sde2d").horizon
    assert int(float(step)) == 2 * per_batch and int(float(labelled)) == per_batch   # fitted after the tracker's batch, on its states
    assert metrics["real_env_steps"] == 3 * per_batch


def test_the_first_random_batches_ignore_the_policy():
    from tensordict.nn import TensorDictModule
    from sbrl.envs import make
    from sbrl.trainers.algorithms.common import make_collector

    real = make("cartpole", batch_size=4, seed=0)
    still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1), ["observation"], ["action"])
    collector = make_collector(train_config(), real, still, 400, 800, init_random_frames=400)
    first, second = (batch["action"].abs() for batch in collector)
    collector.shutdown()
    assert float(first.mean()) > 5 and float(first.max()) <= 20 and float(second.max()) == 0


def test_every_real_batch_has_its_own_seed_also_while_the_trainer_waits_for_the_random_frames():
    """Three random batches are three different batches (the stepper's iteration, which seeded them before, stands
    still until TorchRL's Trainer has the random frames), and a collector resumed at batch k collects batch k again."""
    from sbrl.envs import make
    from sbrl.trainers.algorithms.common import make_collector
    from tensordict.nn import TensorDictModule

    real = make("rocket", batch_size=4, seed=0)
    still = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 3), ["observation"], ["action"])
    fresh = make_collector(train_config(), real, still, 160, 480, init_random_frames=480)
    batches = [b.clone() for b in fresh]
    fresh.shutdown()
    assert len(batches) == 3
    for one, other in ((0, 1), (1, 2), (0, 2)):
        assert not torch.equal(batches[one]["action"], batches[other]["action"])
        assert not torch.equal(batches[one][("next", "observation")], batches[other][("next", "observation")])
    resumed = make_collector(train_config(), real, still, 160, 320, first_batch=1, init_random_frames=320)
    again = next(iter(resumed)).clone()
    resumed.shutdown()
    torch.testing.assert_close(again["action"], batches[1]["action"])
    torch.testing.assert_close(again[("next", "observation")], batches[1][("next", "observation")])
    with pytest.raises(ValueError, match="first_batch"):
        make_collector(train_config(), real, still, 160, 320, first_batch=-1)


def test_policy_init_starts_from_saved_weights_and_rejects_what_does_not_fit(tmp_path):
    from sbrl.envs import make
    from sbrl.modules import DeterministicPolicy
    from sbrl.trainers.algorithms.soft_barrier import load_policy_init

    real = make("sde2d")
    saved, fresh = DeterministicPolicy.from_env(real), DeterministicPolicy.from_env(real)
    torch.save(saved.state_dict(), tmp_path / "policy.pt")
    load_policy_init(fresh, str(tmp_path / "policy.pt"))
    assert all(torch.equal(a, b) for a, b in zip(saved.state_dict().values(), fresh.state_dict().values()))
    torch.save(DeterministicPolicy.from_env(real, hidden=8).state_dict(), tmp_path / "small.pt")
    with pytest.raises(ValueError, match=r"does not fit the policy: expected .*'module.mlp.0.weight': \(64, 2\)"):
        run_training(train_config(f"algo.networks.policy_init={tmp_path / 'small.pt'}"), tmp_path / "run")
    with pytest.raises(FileNotFoundError, match="algo.networks.policy_init=.*no such file"):
        run_training(train_config(f"algo.networks.policy_init={tmp_path / 'none.pt'}"), tmp_path / "run")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_a_diverging_run_stops_clearly_and_keeps_its_last_good_checkpoint(tmp_path, monkeypatch):
    import sbrl.trainers.soft_barrier_stepper as stepper_module

    real_fit, calls = stepper_module.fit_model, []

    def fit_then_diverge(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise TrainingDivergedError("model NLL diverged at step 3: nan.")
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(stepper_module, "fit_model", fit_then_diverge)
    with pytest.raises(TrainingDivergedError, match="last good checkpoint is .*checkpoint.pt"):
        run_training(train_config(), tmp_path)
    assert load_checkpoint(tmp_path / "checkpoint.pt")["trainer"]["collected_frames"] == 800


@pytest.mark.slow
def test_cartpole_first_iteration_at_full_size_no_longer_diverges(tmp_path):
    """Seed 1's first policy phase used to explode: policy loss 373 -> 1.3e6 in 10 steps with neither
    clamp, imagined |x_dot| 1.6e5 with the barrier's clamp alone (see SoftBarrier, NeuralSDE.input_clip)."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=[
            "env=cartpole", "seed=1", "env.iterations=1", "evaluation.episodes=20", "final.episodes=20",
            "algo.bound.model_steps=0", "algo.bound.steps=5", "algo.bound.episodes=5", "algo.bound.heldout_episodes=20", "plots=false",
            "progress=false", "logger=none",
        ])
    metrics = run_training(cfg, tmp_path)
    assert metrics["real_env_steps_detail"]["training"] == 64 * 100 and math.isfinite(metrics["return_mean"])
    # the system's task metrics (Cartpole.task_metrics), written by the app for every algorithm
    assert 0 <= metrics["cartpole_balance"]["balanced_share"] <= 1


def test_the_soft_barrier_config_takes_its_defaults_from_the_losses_and_the_yaml_only_what_differs():
    import inspect

    from sbrl.objectives import BarrierLoss, SoftBarrierPolicyLoss
    from sbrl.trainers import PhaseSizes

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train")
    yaml = OmegaConf.load(Path(CONFIG_DIR) / "algo" / "soft_barrier.yaml")
    for section, target in (("barrier", BarrierLoss), ("policy", SoftBarrierPolicyLoss)):
        stated = set(yaml[section])
        for name, param in inspect.signature(target).parameters.items():
            if name in cfg.algo[section] and name not in stated:
                assert cfg.algo[section][name] == param.default, (section, name)
        for name in stated:  # what the YAML states differs from the default (or it would not be there)
            assert inspect.signature(target).parameters[name].default != yaml[section][name], (section, name)
    assert dict(cfg.algo.loop) == {k: v for k, v in PhaseSizes().__dict__.items()}, "sde2d runs on PhaseSizes' defaults"
    assert "loop" not in yaml and "networks" not in yaml


def test_sbrl_env_config_composes_with_torchrl_collector_config():
    from torchrl.trainers.algorithms.configs.collectors import CollectorConfig

    from sbrl.configs import SafeControlEnvConfig, register_configs

    register_configs()
    cfg = OmegaConf.structured(
        CollectorConfig(create_env_fn=SafeControlEnvConfig(name="cartpole", batch_size=4, seed=0), frames_per_batch=40, total_frames=40)
    )
    collector = instantiate(cfg)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 40 and batch["next", "observation"].shape[-1] == 4
    assert torch.isfinite(batch["next", "unsafe_margin"]).all()


@pytest.mark.parametrize("name", ["sde2d", "cartpole", "rocket", "quadrotor"])
def test_the_env_files_override_example_composes_and_reaches_the_system(name):
    """Each conf/env file's comment gives a +env.real.overrides... example; it must work as written."""
    import re

    text = (CONFIG_DIR / "env" / f"{name}.yaml").read_text()
    example = re.search(r"(\+env\.real\.overrides\.(\w+)=([\d.]+))", text)
    assert example, f"conf/env/{name}.yaml has no override example"
    override, key, value = example.groups()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=[f"env={name}", override])
    noise = instantiate(cfg.env.real).system.noise_std.tolist()
    default = instantiate(cfg.env.real, overrides={}).system.noise_std.tolist()
    assert key.endswith("noise") and float(value) not in default
    assert any(abs(v - float(value)) < 1e-6 for v in noise), (override, noise)


def test_one_of_torchrls_own_env_configs_is_refused_with_the_choices():
    from sbrl.train import check_train_config

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=["env=gym"])
    with pytest.raises(ValueError, match=r"is not an sbrl-train env config \(it has no env.real.name\): choose one of sde2d, cartpole, rocket, quadrotor"):
        check_train_config(cfg)
