"""The package's structure, drawn from its imports: layers, no circles, one home per concept.

Layers, lowest first (an import may only go to the same layer or a lower one):
  data -> models -> config -> losses / metrics / postprocess / viz / checkpoint /
  pretrained / distributed / progress -> inference / export / commands ->
  evaluation / predict -> train -> released.
Lazy imports inside functions count like top-level ones.
"""

from __future__ import annotations

import ast
import pathlib
import re

import pytest

from rangeformer_jax import config as config_lib
from rangeformer_jax.data import datasets

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = REPO / "rangeformer_jax"

LAYERS = {
    "rangeformer_jax": 0,
    "rangeformer_jax.data": 0,
    "rangeformer_jax.data.storage": 0,  # the path layer: every file and object goes through it
    "rangeformer_jax.models": 1,
    "rangeformer_jax.config": 2,
    "rangeformer_jax.losses": 3,
    "rangeformer_jax.metrics": 3,
    "rangeformer_jax.postprocess": 3,
    "rangeformer_jax.viz": 3,
    "rangeformer_jax.corruption_viz": 3,
    "rangeformer_jax.checkpoint": 3,
    "rangeformer_jax.pretrained": 3,
    "rangeformer_jax.distributed": 3,
    "rangeformer_jax.progress": 3,
    "rangeformer_jax.inference": 4,
    "rangeformer_jax.inference_device": 4,
    "rangeformer_jax.export": 4,
    "rangeformer_jax.commands": 4,
    "rangeformer_jax.evaluation": 5,
    "rangeformer_jax.predict": 5,
    "rangeformer_jax.robustness": 5,
    "rangeformer_jax.train": 6,
    "rangeformer_jax.released": 7,
}


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _imports(path: pathlib.Path, modules) -> set[str]:
    """The package modules a file imports (top level and inside functions)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in modules)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if not node.module.startswith("rangeformer_jax"):
                continue
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in modules else node.module)
    return out


def _layer(module: str) -> int:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in LAYERS:
            return LAYERS[key]
    raise KeyError(f"{module}: no layer assigned; add it to LAYERS")


@pytest.fixture(scope="module")
def graph():
    modules = _modules()
    return {m: _imports(p, modules) - {m} for m, p in modules.items()}


def test_no_upward_import(graph):
    upward = [
        f"{m} (layer {_layer(m)}) imports {d} (layer {_layer(d)})"
        for m, deps in graph.items()
        for d in deps
        if _layer(d) > _layer(m)
    ]
    assert not upward, "\n".join(upward)


def test_no_import_circle(graph):
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(d) :] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_inference_is_free_of_training(graph):
    for m in (
        "rangeformer_jax.inference",
        "rangeformer_jax.evaluation",
        "rangeformer_jax.checkpoint",
    ):
        seen, todo = set(), [m]
        while todo:
            for d in graph[todo.pop()]:
                if d not in seen:
                    seen.add(d)
                    todo.append(d)
        assert "rangeformer_jax.train" not in seen, m
        assert "optax" not in (PACKAGE / (m.split(".")[-1] + ".py")).read_text()


def test_inference_is_the_library_not_the_commands(graph):
    """The Predictor's module labels arrays: files, workdir runs, progress, settings
    records and the processes of a run belong to the commands (predict, eval)."""
    commands = {
        "rangeformer_jax.commands", "rangeformer_jax.predict", "rangeformer_jax.evaluation",
        "rangeformer_jax.progress", "rangeformer_jax.distributed",
        "rangeformer_jax.data.point_files",
    }  # fmt: skip
    assert not graph["rangeformer_jax.inference"] & commands
    tree = ast.parse((PACKAGE / "inference.py").read_text())
    calls = {
        n.func.id
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
    }
    assert not calls & {"print", "open"}


def test_no_dataset_name_comparisons_outside_the_registry():
    names = "|".join(sorted(datasets.DATASETS))
    pattern = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    hits = [
        f"{p.relative_to(REPO)}:{i}: {line.strip()}"
        for p in list(PACKAGE.rglob("*.py")) + list((REPO / "benchmarks").glob("*.py"))
        if p.name != "datasets.py"
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not hits, "\n".join(hits)


def test_functions_are_short():
    """No function outside tests longer than ~80 lines (docstring included)."""
    long = []
    files = list(PACKAGE.rglob("*.py")) + list((REPO / "benchmarks").glob("*.py"))
    files += [REPO / "launch.py", *sorted((REPO / "configs").glob("*.py"))]
    for p in files:
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 85:
                    long.append(f"{p.relative_to(REPO)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)


@pytest.mark.parametrize(
    "name,arg",
    [
        ("demo", None), ("demo", "test"), ("kitti", None), ("kitti", "tiny"),
        ("kitti", "variant=tiny,sample=True"), ("kitti_str", None), ("nuscenes", "str"),
        ("panoptic_kitti", "test"), ("scribblekitti", None), ("kitti_cenet", None),
        ("kitti_cenet", "test"), ("kitti_fidnet", None), ("kitti_fidnet", "tiny"),
        ("kitti", "network=cenet,variant=test,sample=True"),
        ("released", "darknet53-crf"), ("released", "squeezesegV2"),
        ("released", "salsanext,sample=True"), ("kitti_rangenet", None),
        ("kitti_rangenet", "squeezesegV2,sample=True"), ("kitti_salsanext", None),
    ],
)  # fmt: skip
def test_config_files_only_set_declared_keys(name, arg):
    import importlib

    module = importlib.import_module(f"configs.{name}")
    config_lib.check_known_keys(module.get_config(arg))


def test_config_keys_are_declared_in_one_file():
    """Only rangeformer_jax/config.py declares config groups (ConfigDict defaults)."""
    others = [
        p.relative_to(REPO)
        for p in list(PACKAGE.rglob("*.py")) + list((REPO / "configs").glob("*.py"))
        if p.name != "config.py" and re.search(r"ConfigDict\(\s*\)|_config\(\) ->", p.read_text())
    ]
    assert not others, others


def test_kitti_presets_and_arguments():
    from configs import kitti

    tiny, explicit = kitti.get_config("tiny"), kitti.get_config("variant=tiny,sample=True")
    assert tiny.to_dict() == explicit.to_dict()
    assert tiny.model.variant == "tiny" and tiny.data.width == 512
    assert tiny.data.root.endswith("semantickitti") and pathlib.Path(tiny.data.root).is_absolute()
    paper = kitti.get_config("variant=tiny")  # the tiny model at the paper's scale
    assert paper.data.width == 2048 and paper.model.dtype == "bfloat16"
    with pytest.raises(ValueError, match="choose from"):
        kitti.get_config("variant=tiny,smaple=True")


def test_object_storage_is_reached_through_the_path_layer_only():
    """gs:// and s3:// are one module's business (data/storage.py), not per-module branches."""
    libraries = {"fsspec", "gcsfs", "s3fs", "etils", "boto3", "botocore", "google"}
    hits = []
    for p in PACKAGE.rglob("*.py"):
        if p.name == "storage.py" and p.parent.name == "data":
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            hits += [f"{p.relative_to(REPO)}: {n}" for n in names if n.split(".")[0] in libraries]
    assert not hits, "\n".join(hits)
