"""The package's layers: every import of an sbrl module goes to its own layer or one below (none runs back up)."""

import ast
from pathlib import Path

import sbrl

ROOT = Path(sbrl.__file__).resolve().parent

# lowest first; a module may import from its own layer and the ones before it
LAYERS = [
    ("sbrl._validation", "sbrl.stats"),
    ("sbrl.modules",),
    ("sbrl.envs",),
    ("sbrl.control",),
    ("sbrl.objectives",),
    ("sbrl.trainers.common", "sbrl.trainers.model_phase", "sbrl.trainers.barrier_phase", "sbrl.trainers.policy_phase", "sbrl.trainers.guide_phase",
     "sbrl.trainers.soft_barrier_stepper", "sbrl.trainers.cmdp_stepper", "sbrl.trainers.replay", "sbrl.trainers.selection",
     "sbrl.trainers.checkpointing", "sbrl.trainers.trainer_state", "sbrl.trainers.accounting", "sbrl.trainers.__init__"),
    ("sbrl.evaluation", "sbrl.certificates", "sbrl.plotting", "sbrl.configs"),
    ("sbrl.trainers.algorithms",),
    ("sbrl.train", "sbrl.demo", "sbrl.table", "sbrl.runs", "sbrl.__init__"),
]


def layer_of(module: str) -> int:
    best = None
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + "."):
                if best is None or len(prefix) > best[1]:
                    best = (index, len(prefix))
    assert best is not None, f"{module} is in no layer of this test; add it to LAYERS"
    return best[0]


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts)


def runtime_imports(tree: ast.Module):
    """sbrl imports outside ``if TYPE_CHECKING:`` blocks (type-only imports do not run)."""
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sbrl") and node.level == 0:
            yield node.module, node.lineno
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("sbrl"):
                    yield alias.name, node.lineno


def test_no_import_runs_back_up_a_layer():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        if "conf" in path.relative_to(ROOT).parts:
            continue
        name = module_name(path)
        own = layer_of(name)
        for target, line in runtime_imports(ast.parse(path.read_text())):
            if target == "sbrl":
                continue
            if layer_of(target) > own:
                upward.append(f"{name}:{line} imports {target}")
    assert not upward, "imports that run back up a layer:\n" + "\n".join(upward)


def test_the_layer_check_catches_an_upward_import():
    tree = ast.parse("from sbrl.envs.safety_spec import SafetySpec\n")
    (target, _), = runtime_imports(tree)
    assert layer_of(target) > layer_of("sbrl.modules.barrier")
    guarded = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from sbrl.envs import SafetySpec\n")
    assert list(runtime_imports(guarded)) == []
