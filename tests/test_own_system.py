"""A system defined outside sbrl, trained through sbrl-train (Hydra app, searchpath, joblib launcher) and tabled."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from conftest import SHORT_RUN
from sbrl.configs import make_env, system_class
from sbrl.envs import Box, NormReward, SafetySpec
from sbrl.train import CONFIG_DIR, run_training

HERE = Path(__file__).resolve().parent / "own_system"


@pytest.fixture
def user_dirs(tmp_path):
    """A user's module directory (on PYTHONPATH) and config directory, outside the sbrl package."""
    code, conf = tmp_path / "code", tmp_path / "my_conf"
    code.mkdir()
    (conf / "env").mkdir(parents=True)
    shutil.copy(HERE / "wall.py", code / "wall.py")
    shutil.copy(HERE / "env_wall.yaml", conf / "env" / "wall.yaml")
    return code, conf


@pytest.mark.slow
def test_a_system_of_your_own_trains_through_the_app_under_the_joblib_launcher(user_dirs, tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    code, conf = user_dirs
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(code), os.environ.get("PYTHONPATH")) if p))
    cmd = [sys.executable, "-m", "sbrl.train", "-m", f"hydra.searchpath=[file://{conf}]", "env=wall",
           f"hydra.sweep.dir={tmp_path / 'sweep'}", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1", *SHORT_RUN]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = [json.loads(p.read_text()) for p in sorted((tmp_path / "sweep").rglob("metrics.json"))]
    assert sorted(r["seed"] for r in runs) == [0, 1]
    assert {r["system"] for r in runs} == {"wall"} and all(r["real_env_steps_detail"]["training"] == 2 * 16 * 40 for r in runs)
    assert runs[0]["config"]["env"]["real"]["system"]["_target_"] == "wall.Wall"
    table = subprocess.run([sys.executable, "-m", "sbrl.table", str(tmp_path / "sweep")], capture_output=True, text=True, env=env)
    assert table.returncode == 0 and "| metric | method | wall{wall.Wall} |" in table.stdout and "2 seeds" in table.stdout


def test_an_import_path_with_overrides_builds_the_system(user_dirs, monkeypatch):
    code, _ = user_dirs
    monkeypatch.syspath_prepend(str(code))
    env = make_env("wall", batch_size=3, seed=0, system="wall.Wall", overrides={"noise": 0.3})
    assert env.batch_size.numel() == 3 and env.system.noise_std.tolist() == pytest.approx([0.0, 0.3])


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["env.real.name=sde2d"], "env.real.name='sde2d' is a built-in system's name"),
        (["env.real.system._target_=nowhere.Nothing"], "cannot import 'nowhere.Nothing'"),
        (["env.real.system._target_=sbrl.envs.SafetySpec"], "not a subclass of sbrl.envs.ControlSystem"),
    ],
)
def test_a_wrong_own_system_is_rejected_before_training(user_dirs, monkeypatch, tmp_path, overrides, message):
    code, conf = user_dirs
    monkeypatch.syspath_prepend(str(code))
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=[f"hydra.searchpath=[file://{conf}]", "env=wall", *SHORT_RUN, *overrides])
    with pytest.raises(ValueError, match=message):
        run_training(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_system_class_names_the_class_of_each_form():
    from sbrl.envs import SDE2D

    assert system_class("sbrl.envs.SDE2D") is SDE2D
    assert system_class({"_target_": "sbrl.envs.SDE2D"}) is SDE2D
    assert system_class(SDE2D()) is SDE2D


SHAPES = {"halfspace": "shapes.HalfSpaceCart", "product": "shapes.ProductCart", "planar_ball": "shapes.PlanarBall"}
TINY_OWN = ["env.iterations=2", "env.real.batch_size=8", "algo.networks.model_hidden=32", *SHORT_RUN, "plots=true"]


def own_config(name, *overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("train", overrides=[f"env.real.name={name}", f"env.real.system={SHAPES[name]}", *TINY_OWN, *overrides])


@pytest.mark.slow
def test_every_unsafe_set_shape_gets_its_certificates_plots_and_its_own_column(monkeypatch, tmp_path):
    """Su on some coordinates only (a half-space, a Product with a free coordinate, a ball on two of four): the final
    measurement writes finite grid numbers on 2-D systems, a stated reason elsewhere, and the table names each system."""
    monkeypatch.syspath_prepend(str(HERE))
    for name in SHAPES:
        metrics = run_training(own_config(name), tmp_path / name)
        saved = json.loads((tmp_path / name / "metrics.json").read_text())
        assert "errors" not in saved and saved["system"] == name and math.isfinite(saved["bound"]["c_martingale"])
        grid = saved["grid_check"]
        if name == "planar_ball":
            assert grid == {"null": "the grid check covers 2-D state spaces only; this one has 4 dimensions"}
        else:
            assert all(grid[k] is not None and math.isfinite(grid[k]) for k in ("eta_grid", "lam_u_grid", "lam_u_certified", "c_certified"))
            assert grid["lam_u_certified"] > 0 and "unsafe" in grid["holds"]
        assert {"trajectories.png", "barrier.png", "curves.png"} <= set(metrics["plots"])
    table = subprocess.run([sys.executable, "-m", "sbrl.table", str(tmp_path)], capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH=str(HERE)))
    assert table.returncode == 0, table.stderr
    header = table.stdout.splitlines()[0]
    for name, target in SHAPES.items():
        assert f"{name}{{{target}}}" in header


def test_a_factory_of_your_own_under_a_built_in_name_is_refused_before_training(tmp_path):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=["env.real._target_=shapes.make_env", *SHORT_RUN])
    with pytest.raises(ValueError, match=r"env.real.name='sde2d' is a built-in system's name, but env.real._target_='shapes.make_env'"):
        run_training(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_wrong_dynamics_or_an_initial_set_inside_su_is_refused_at_construction(monkeypatch):
    monkeypatch.syspath_prepend(str(HERE))
    import shapes

    class Narrow(shapes.HalfSpaceCart):
        def dynamics(self, state, action):
            return state[..., 1:]  # (*batch, 1) for a 2-D state

    class Flat(shapes.HalfSpaceCart):
        def dynamics(self, state, action):
            return state[..., 1]

    for cls, shape in ((Narrow, r"\(2, 1\)"), (Flat, r"\(2,\)")):
        with pytest.raises(ValueError, match=rf"{cls.__name__}.dynamics\(state, action\) must return .* but returned shape {shape}"):
            cls()
    with pytest.raises(ValueError, match="initial_set meets unsafe_set"):
        SafetySpec(2, Box([0.9, -0.05], [1.1, 0.05]), Box([1.0], [math.inf], dims=(0,)), Box([-3.0, -3.0], [3.0, 3.0]), NormReward((0,)))


@pytest.mark.slow
def test_a_trained_policy_is_one_call_away_and_reproduces_the_run(tmp_path):
    from sbrl import load_env, load_policy
    from sbrl.evaluation import evaluate_policy
    from sbrl.trainers.common import SeedStream, derived_seed

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("train", overrides=TINY_OWN[:3] + SHORT_RUN + ["plots=false"])
    metrics = run_training(cfg, tmp_path)
    policy = load_policy(tmp_path)
    env = load_env(tmp_path, batch_size=None)
    again = evaluate_policy(env, policy, episodes=metrics["evaluation_episodes"], seed=derived_seed(cfg.seed, SeedStream.FINAL_EVALUATION))
    assert again.safe_rate == metrics["safe_rate"] and again.return_mean == pytest.approx(metrics["return_mean"], abs=1e-5)
    fresh = evaluate_policy(load_env(tmp_path, batch_size=None), policy, episodes=200, seed=12345)
    assert abs(fresh.return_mean - metrics["return_mean"]) < 5 * max(metrics["return_std"], 1e-3)
    saved = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert set(saved) == {"policy", "barrier"} and saved["barrier"] is not None
    assert "policy.pt" in (tmp_path / "train.log").read_text()
