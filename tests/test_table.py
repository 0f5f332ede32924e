"""sbrl-table on hand-written metrics files: a seed counts once, systems under other configurations stay apart, no stray files."""

import json


from sbrl.table import main as table_main
from sbrl.table import summarize


def write_run(directory, algo="soft_barrier", system="sde2d", seed=0, safe_rate=1.0, overrides=None, system_node=None):
    directory.mkdir(parents=True)
    real = {"name": system, "overrides": overrides or {}, "system": system_node}
    metrics = {"system": system, "algo": algo, "seed": seed, "safe_rate": safe_rate, "return_mean": -70.0 - seed,
               "practical_bound": 0.99, "real_env_steps": 100, "timing": {"train_seconds": 1.0}, "config": {"env": {"real": real}},
               "training_safety": {"episodes": 10, "unsafe_episodes": 3 + seed}}
    (directory / "metrics.json").write_text(json.dumps(metrics))


def test_a_repeated_seed_counts_once_with_a_warning(tmp_path, capsys):
    write_run(tmp_path / "a", seed=0, safe_rate=1.0)
    write_run(tmp_path / "b", seed=0, safe_rate=0.0)
    write_run(tmp_path / "c", seed=1, safe_rate=1.0)
    assert table_main([str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "2 seeds" in captured.out and "| s_e | soft_barrier | 100.0% (0.0) |" in captured.out
    assert "| unsafe episodes while training | soft_barrier | 3.5 (0.7) |" in captured.out
    assert "repeats seed 0" in captured.err and "b/metrics.json" in captured.err


def test_runs_of_a_system_under_other_overrides_or_another_class_are_kept_apart(tmp_path, capsys):
    write_run(tmp_path / "plain", seed=0)
    write_run(tmp_path / "noisy", seed=0, safe_rate=0.5, overrides={"noise": 0.1})
    cells = summarize([json.loads((tmp_path / d / "metrics.json").read_text()) | {"_path": d} for d in ("plain", "noisy")])
    assert set(cells) == {("soft_barrier", "sde2d"), ("soft_barrier", "sde2d{noise=0.1}")}
    assert "differ in their system's configuration" in capsys.readouterr().err
    write_run(tmp_path / "own", system="wall", system_node={"_target_": "mypkg.Wall"})
    assert table_main([str(tmp_path)]) == 0
    assert "wall{mypkg.Wall}" in capsys.readouterr().out


def test_no_plot_is_written_unless_asked(tmp_path, monkeypatch):
    write_run(tmp_path / "runs" / "a")
    monkeypatch.chdir(tmp_path)
    assert table_main([str(tmp_path / "runs")]) == 0
    assert not list(tmp_path.rglob("*.png"))
    assert table_main([str(tmp_path / "runs"), "--png", str(tmp_path / "eff.png")]) == 0
    assert (tmp_path / "eff.png").stat().st_size > 1000


def test_the_csv_lists_methods_and_systems_in_the_table_order(tmp_path, capsys):
    write_run(tmp_path / "r", algo="reference", system="cartpole")
    write_run(tmp_path / "p", algo="ppo_lag", system="sde2d")
    write_run(tmp_path / "s", algo="soft_barrier", system="rocket")
    write_run(tmp_path / "t", algo="soft_barrier", system="sde2d")
    assert table_main([str(tmp_path), "--csv", str(tmp_path / "t.csv")]) == 0
    rows = [line.split(",")[:2] for line in (tmp_path / "t.csv").read_text().splitlines()[1:]]
    assert rows == [["soft_barrier", "sde2d"], ["soft_barrier", "rocket"], ["ppo_lag", "sde2d"], ["reference", "cartpole"]]


def test_equal_budgets_and_steps_to_the_first_safe_evaluation(tmp_path):
    """A baseline's s_e at 1x and 5x the soft barrier's real steps is its last evaluation within each budget."""
    runs = []
    for algo, steps, evaluations in (
        ("soft_barrier", 100, [(50, 0.5, -90.0), (100, 1.0, -70.0)]),
        ("ppo_lag", 2000, [(100, 0.2, -300.0), (400, 0.6, -200.0), (500, 0.9995, -150.0), (2000, 1.0, -100.0)]),
        ("focops", 2000, [(100, 0.2, -300.0), (2000, 0.99, -120.0)]),
    ):
        write_run(tmp_path / algo, algo=algo)
        metrics = json.loads((tmp_path / algo / "metrics.json").read_text())
        metrics["real_env_steps"] = steps
        metrics["evaluations"] = [{"real_env_steps": s, "safe_rate": r, "return_mean": j} for s, r, j in evaluations]
        runs.append(metrics | {"_path": algo})
    cells = summarize(runs)
    ppo = cells[("ppo_lag", "sde2d")]
    assert ppo["s_e @1x"][0] == 20.0 and ppo["s_e @5x"][0] == 99.95 and ppo["J @20x"][0] == -100.0
    assert ppo["first_safe"] == ([500], 1) and cells[("soft_barrier", "sde2d")]["first_safe"] == ([100], 1)
    assert cells[("focops", "sde2d")]["first_safe"] == ([], 1)
    for run in runs:
        (tmp_path / run["_path"] / "metrics.json").write_text(json.dumps({k: v for k, v in run.items() if k != "_path"}))
    assert table_main([str(tmp_path)]) == 0


def test_a_cmdp_run_under_the_cost_indicator_is_a_method_of_its_own(tmp_path):
    """PPO-L constraining the 0/1 cost is not a seed of the paper's PPO-L (signed cost): both keep their seed 0."""
    write_run(tmp_path / "paper", algo="ppo_lag", seed=0, safe_rate=0.0)
    write_run(tmp_path / "cost", algo="ppo_lag", seed=0, safe_rate=1.0)
    metrics = json.loads((tmp_path / "cost" / "metrics.json").read_text())
    metrics["config"]["algo"] = {"constraint": {"signal": "cost", "limit": 0.0, "cumulative": False}}
    (tmp_path / "cost" / "metrics.json").write_text(json.dumps(metrics))
    cells = summarize([json.loads((tmp_path / d / "metrics.json").read_text()) | {"_path": d} for d in ("paper", "cost")])
    assert set(cells) == {("ppo_lag", "sde2d"), ("ppo_lag[cost <= 0]", "sde2d")}
    assert cells[("ppo_lag[cost <= 0]", "sde2d")]["s_e"][0] == 100.0 and cells[("ppo_lag", "sde2d")]["s_e"][0] == 0.0


def test_the_per_seed_table_lists_every_seed_in_order_and_the_budgets_of_the_baselines(tmp_path, capsys):
    write_run(tmp_path / "sb0", seed=0)
    write_run(tmp_path / "sb1", seed=1, safe_rate=0.5)
    write_run(tmp_path / "ppo", algo="ppo", seed=0, safe_rate=0.0)
    ppo = json.loads((tmp_path / "ppo" / "metrics.json").read_text())
    ppo["evaluations"] = [{"real_env_steps": 100, "safe_rate": 1.0, "return_mean": -90.0}, {"real_env_steps": 500, "safe_rate": 0.2, "return_mean": -50.0}]
    (tmp_path / "ppo" / "metrics.json").write_text(json.dumps(ppo))
    assert table_main([str(tmp_path), "--per-seed"]) == 0
    out = capsys.readouterr().out
    assert "| sde2d | soft_barrier | 0, 1 | 100.0 / 50.0% | -70.0 / -71.0 |  | 3 / 4 of 10 | 100 |" in out
    assert "| sde2d | ppo | 0 | 0.0% | -70.0 |  | 3 of 10 | 100 | 100.0 | -90.0 | 20.0 | 1 |" in out


def test_a_run_whose_final_measurement_did_not_finish_is_left_out_with_a_warning(tmp_path, capsys):
    write_run(tmp_path / "done", seed=0)
    write_run(tmp_path / "cut", seed=1, safe_rate=0.0)
    cut = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    (tmp_path / "cut" / "metrics.json").write_text(json.dumps(dict(cut, incomplete="the final measurement did not finish")))
    assert table_main([str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "1 seed," in captured.out and "| s_e | soft_barrier | 100.0% (0.0) |" in captured.out
    assert "cut/metrics.json is left out: the final measurement did not finish" in captured.err


def test_an_env_factory_of_your_own_gets_its_own_column(tmp_path, capsys):
    write_run(tmp_path / "genuine", seed=0)
    write_run(tmp_path / "borrowed", seed=0, safe_rate=0.5)
    borrowed = json.loads((tmp_path / "borrowed" / "metrics.json").read_text())
    borrowed["config"]["env"]["real"]["_target_"] = "mine.make_env"
    (tmp_path / "borrowed" / "metrics.json").write_text(json.dumps(borrowed))
    assert table_main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| metric | method | sde2d | sde2d{mine.make_env} |" in out and "| s_e | soft_barrier | 100.0% (0.0) | 50.0% (0.0) |" in out


def test_the_table_names_env_reals_own_factory_as_the_configs_do():
    from sbrl.configs import MAKE_ENV, SafeControlEnvConfig
    from sbrl.table import MAKE_ENV as TABLE_MAKE_ENV

    assert TABLE_MAKE_ENV == MAKE_ENV == SafeControlEnvConfig._target_
