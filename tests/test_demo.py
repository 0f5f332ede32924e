"""The install-check demo and its Hydra config."""

import pytest
from hydra import compose, initialize_config_dir

from sbrl.demo import CONFIG_DIR, check_config, format_table, run_demo


def demo_config(*overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return compose("demo", overrides=list(overrides))


def test_default_config_is_valid_and_covers_every_system():
    cfg = demo_config()
    check_config(cfg)
    assert list(cfg.systems) == ["sde2d", "cartpole", "rocket", "quadrotor"] and cfg.episodes == 500


def test_demo_rows_match_the_spec_facts():
    rows = {r["system"]: r for r in run_demo(episodes=200, seed=0)}
    # a slow linear gain is safe on sde2d (method.md, section 8); the falling pole drags the cart into Su
    assert rows["sde2d"]["safe_rate"] >= 0.99
    assert rows["cartpole"]["safe_rate"] < 0.5
    low, high = rows["sde2d"]["ci"]
    assert low <= rows["sde2d"]["safe_rate"] <= high
    assert "sde2d" in format_table(list(rows.values()), 200)


@pytest.mark.parametrize(
    "override, message",
    [("episodes=0", "episodes=0 is invalid"), ("systems=[sde2d,pendulum]", r"unknown \['pendulum'\]")],
)
def test_impossible_config_is_rejected_before_running(override, message):
    with pytest.raises(ValueError, match=message):
        check_config(demo_config(override))
