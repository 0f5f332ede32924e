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
    # the reference controllers: safe on sde2d, rocket and quadrotor; catching the pole drags the cart into Su
    for name in ("sde2d", "rocket", "quadrotor"):
        assert rows[name]["safe_rate"] == 1.0, name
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


def test_results_are_saved_as_metrics_and_png(tmp_path):
    import json

    rows = run_demo(episodes=20, seed=0, systems=["sde2d", "cartpole"])
    from sbrl.demo import save_results

    metrics, picture = save_results(rows, tmp_path / "out")
    saved = json.loads(metrics.read_text())
    assert [m["system"] for m in saved] == ["sde2d", "cartpole"] and "safe_rate" in saved[0]
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and picture.stat().st_size > 10_000


def test_draw_set_draws_the_unsafe_parts_on_the_plotted_plane():
    import matplotlib.pyplot as plt

    from sbrl.envs import make_system
    from sbrl.plotting import draw_set

    fig, ax = plt.subplots()
    assert draw_set(ax, make_system("sde2d").safety_spec.unsafe_set, (0, 1)) == [pytest.approx((-1.0, 0.0, 1.2, 1.7))]
    assert draw_set(ax, make_system("quadrotor").safety_spec.unsafe_set, (0, 1)) == [pytest.approx((-5.5, -3.5, -5.0, -3.0))]
    assert draw_set(ax, make_system("cartpole").safety_spec.unsafe_set, (0, 1)) == [(-3.0, -0.75, None, None)]
    assert len(ax.patches) == 3
    plt.close(fig)


def test_barrier_level_sets_of_a_half_space_unsafe_set_span_the_state_space():
    import math

    import matplotlib.pyplot as plt

    from sbrl.envs import Box, Product, SafetySpec
    from sbrl.modules import SoftBarrier
    from sbrl.plotting import plot_barrier_levels

    spec = SafetySpec(2, initial_set=Box([-1.1, -0.05], [-0.9, 0.05]),
                      unsafe_set=Product([Box([1.0], [math.inf], dims=(0,), sample_high=[3.0])], state_dim=2),
                      state_space=Box([-3.0, -2.0], [3.0, 2.0]), reward=lambda s, a: -s[..., 0].abs())
    fig, ax = plt.subplots()
    plot_barrier_levels(ax, SoftBarrier.from_spec(spec, hidden=8), spec, resolution=20)
    assert ax.get_xlim() == (-3.0, 3.0) and ax.get_ylim() == (-2.0, 2.0)  # not +-1000 from the clipped half-space
    plt.close(fig)
