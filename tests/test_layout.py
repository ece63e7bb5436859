"""The package imports run one way (issue 18): utilities at the bottom, then ``sim``, ``labeling``,
perception, the twin, ``model``, the predictor, and evaluation / ingest on top; the CLIs above all. A module may
import its own layer and the layers below it. ``KNOWN`` lists the imports that still run against the
order (or into what ``APART`` keeps apart), each a piece of work of issue 18 (the test fails on any other, and on a listed one that is gone)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DIRS = {"sim": "prefail_jax.sim", "labeling": "prefail_jax.labeling", "model": "prefail_jax.model",
        "prefail_jax": "prefail_jax"}
LAYERS = [("utilities", ("prefail_jax.atomic", "prefail_jax.cache", "prefail_jax.configkit",
                         "prefail_jax.distributed", "prefail_jax")),
          ("sim", ("prefail_jax.sim",)), ("labeling", ("prefail_jax.labeling",)),
          ("perception", ("prefail_jax.perception",)), ("twin", ("prefail_jax.twin",)),
          ("model", ("prefail_jax.model",)),
          ("predictor", ("prefail_jax.predictor",)),
          ("top", ("prefail_jax.evaluation", "prefail_jax.ingest", "prefail_jax.synthetic"))]
APART = {("model", "sim"), ("model", "labeling"), ("model", "perception"), ("model", "twin")}
"""Below it in the order but still not for it: the network takes arrays."""
KNOWN: dict[tuple[str, str], str] = {}  # (importer layer, imported layer): why it is still there (none now)


def layer_of(module: str) -> int:
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    return -1 if best is None else best[0]


def modules():
    for folder, package in DIRS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            yield ".".join([package] + parts), path


def imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            yield max(names, key=lambda n: layer_of(n) if n.startswith("prefail_jax") else -1)
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names)


def test_imports_run_one_way():
    found = {}
    for module, path in modules():
        own = layer_of(module)
        for target in imports(path):
            if not target.startswith("prefail_jax"):
                continue
            theirs = layer_of(target)
            if theirs > own or (LAYERS[own][0], LAYERS[theirs][0]) in APART:
                found.setdefault((LAYERS[own][0], LAYERS[theirs][0]), []).append(f"{module} -> {target}")
    unexpected = {k: v for k, v in found.items() if k not in KNOWN}
    assert not unexpected, f"imports against the layer order: {unexpected}"
    gone = [k for k in KNOWN if k not in found]
    assert not gone, f"fixed, so remove from KNOWN: {gone}"
