"""A system defined outside sbrl, trained through sbrl-train (Hydra app, searchpath, joblib launcher) and tabled."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from conftest import SHORT_RUN
from sbrl.configs import make_env, system_class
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
