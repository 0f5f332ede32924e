"""The README, docs/ and results/ stay what a newcomer needs: short, current, complete, and backed by the committed runs."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from sbrl.table import find_metrics, markdown, summarize
from sbrl.train import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
RESULTS = ROOT / "results"


def test_readme_is_short_and_has_exactly_the_two_set_up_commands():
    text = README.read_text()
    assert len(text) <= 25_000, f"README.md has {len(text):,} characters; keep it at most 25,000 and move the rest to docs/"
    commands = re.findall(r"```bash\n(python3 -m venv .venv[^\n]*)\n```", text)
    assert len(commands) == 2 and commands[0].endswith("sbrl-train") and "pytest" in commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1].split("&& ", 2)[2] in ci, ".ci/run must run the README's test command verbatim"


def test_every_relative_link_of_the_readme_and_the_docs_exists():
    for page in [README, RESULTS / "README.md", ROOT / "benchmarks" / "README.md", *DOCS.glob("*.md")]:
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text()):
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links to {target!r}, which does not exist"


def test_the_readme_table_is_what_sbrl_table_prints_from_results():
    text = README.read_text()
    table = text.split("(tests/test_docs.py checks it) -->\n", 1)[1].split("\n<!-- end of table -->", 1)[0]
    runs = find_metrics([RESULTS])
    assert table.strip() == markdown(summarize(runs)).strip(), "regenerate the README's table with `sbrl-table results`"


def test_every_committed_run_is_listed_in_results_readme_and_nothing_else_is_kept():
    listed = (RESULTS / "README.md").read_text()
    for path in RESULTS.rglob("metrics.json"):
        system, method, seed = path.relative_to(RESULTS).parts[:3]
        assert re.search(rf"\| {system} \| {method} \|", listed), f"{path} is not listed in results/README.md"
        assert re.fullmatch(r"seed\d+", seed) and json.loads(path.read_text())["seed"] == int(seed[4:])
    allowed = {"metrics.json", "README.md", "sample_efficiency.png"}
    stray = [p for p in RESULTS.rglob("*") if p.is_file() and p.name not in allowed]
    assert not stray, f"results/ holds only what backs the table; found {stray[:5]}"
    size = sum(p.stat().st_size for p in RESULTS.rglob("*") if p.is_file())
    assert size <= 2_000_000, f"results/ is {size:,} bytes; at most 2 MB"


def test_no_config_or_result_names_a_path_outside_the_repository():
    outside = re.compile(r"(?<![\w.])(/tmp/|/home/|/root/|/Users/|/work/|[A-Z]:\\)")
    for path in [*(ROOT / "conf").rglob("*.yaml"), *RESULTS.rglob("*.json")]:
        match = outside.search(path.read_text())
        assert match is None, f"{path.relative_to(ROOT)} names a path outside the repository: {match.group(0)!r}..."


def _leaves(node, prefix=""):
    for key, value in node.items():
        if isinstance(value, dict) and value and key not in ("overrides", "loss"):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


@pytest.mark.parametrize("algo", ["soft_barrier", "ppo_lag", "focops"])
def test_every_config_key_is_in_the_configuration_docs(algo):
    documented = (DOCS / "configuration.md").read_text()
    with initialize_config_dir(str(CONFIG_DIR), version_base=None):
        cfg = OmegaConf.to_container(compose("train", overrides=[f"algo={algo}"]), resolve=False)
    cfg.pop("hydra", None)
    missing = [k for k in _leaves(cfg) if not k.startswith("logger.") and "._" not in k and f"`{k}`" not in documented]
    assert not missing, f"docs/configuration.md does not document {missing}"


@pytest.mark.slow
def test_the_api_reference_builds_without_a_warning(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    out = subprocess.run([sys.executable, "-m", "sphinx", "-E", "-W", "--keep-going", "-q", "-b", "html", str(DOCS), str(tmp_path)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    assert (tmp_path / "api.html").stat().st_size > 100_000 and (tmp_path / "experiments.html").exists()
    shutil.rmtree(tmp_path, ignore_errors=True)


@pytest.mark.slow
def test_the_readme_composition_example_runs_as_written():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    code = next(b for b in blocks if "practical_lower_bound" in b)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert 0 <= namespace["result"].safe_rate <= 1 and namespace["bound"].headline == "c_martingale"
    assert 0 <= namespace["bound"].c_martingale <= 1
