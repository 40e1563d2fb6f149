"""The import graph flows one way (README, Architecture), and no module imports another's private name."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Lower layers never import higher ones. Within a layer only the foundation (0) and the run layer (4:
# train uses checkpoint) import each other.
LAYERS = {
    0: (
        "piploco",
        "piploco.config",
        "piploco.go1",
        "piploco.go1.constants",
        "piploco.go1.model",
        "piploco.go1.obs",
        "piploco.go1.control",
        "piploco.terrain",
        "piploco.networks",
        "piploco.fused_mlp",
        "piploco.small_linalg",
        "piploco.rewards",
        "piploco.render",
        "piploco.parallel",
        "piploco.profiling",
        "piploco.wrappers",
    ),
    1: ("piploco.env", "piploco.internal_model", "piploco.ppo", "piploco.planner"),
    2: ("piploco.policy",),
    3: ("piploco.trainer",),
    4: ("piploco.checkpoint", "piploco.train"),
    5: ("piploco.deploy", "piploco.evaluate"),
}
LAYER = {m: n for n, mods in LAYERS.items() for m in mods}
SAME_LAYER_OK = {0, 4}


def _modules():
    for path in sorted((SRC / "piploco").rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), ast.parse(path.read_text())


def _imports(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "piploco":
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                yield (sub if sub in LAYER else node.module), alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "piploco":
                    yield alias.name, None


def test_every_module_has_a_layer():
    assert sorted(m for m, _ in _modules() if m not in LAYER) == []


def test_imports_flow_one_way_and_skip_private_names():
    wrong, private = [], []
    for mod, tree in _modules():
        for target, name in _imports(tree):
            lo, hi = LAYER[target], LAYER[mod]
            if lo > hi or (lo == hi and hi not in SAME_LAYER_OK and target != mod):
                wrong.append(f"{mod} (layer {hi}) imports {target} (layer {lo})")
            if name is not None and name.startswith("_"):
                private.append(f"{mod} imports {target}.{name}")
    assert wrong == [] and private == []
