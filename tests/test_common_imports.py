"""The modules of common/ import each other without a cycle, counting imports inside functions too.

A cycle (a.py imports b.py at the top, b.py imports a.py inside a function) works only as long as nobody moves the
inner import up, and it means neither file can be read or tested without the other. The graph is read from the source
with ``ast``, so an import written anywhere in a file counts, whether or not a test runs the code around it.
"""

import ast
import os

COMMON = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "common")


def imported_common_modules(source: str) -> set[str]:
    """Names of the common/ modules ("model", "envs"...) that ``source``, a file of common/, imports anywhere."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: "from . import x", "from .x import y"
                base = f"common.{node.module}" if node.module else "common"
            else:
                base = node.module or ""
            names = [base] + [f"{base}.{alias.name}" for alias in node.names] if base == "common" else [base]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "common" and len(parts) > 1:
                found.add(parts[1])
    return found


def common_import_graph() -> dict[str, set[str]]:
    """{module: the other common/ modules it imports}, for every common/*.py."""
    graph = {}
    for filename in sorted(os.listdir(COMMON)):
        if filename.endswith(".py"):
            with open(os.path.join(COMMON, filename)) as f:
                module = filename[: -len(".py")]
                graph[module] = imported_common_modules(f.read()) - {module}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None (a depth-first search)."""
    done, path = set(), []

    def visit(module):
        if module in path:
            return path[path.index(module) :] + [module]
        if module in done:
            return None
        path.append(module)
        for imported in sorted(graph.get(module, ())):
            cycle = visit(imported)
            if cycle:
                return cycle
        path.pop()
        done.add(module)
        return None

    for module in sorted(graph):
        cycle = visit(module)
        if cycle:
            return cycle
    return None


def test_the_reader_sees_imports_inside_functions_and_every_spelling():
    source = """
import os
from common.envs import DatasetError
import common.model as model

def main():
    from common.checkpoint import load_policy
    import common.state
    from common import video
    from . import runs
    from .download import download_file
"""
    assert imported_common_modules(source) == {"envs", "model", "checkpoint", "state", "video", "runs", "download"}


def test_find_cycle_finds_one_made_only_by_a_function_level_import():
    # The shape common/ had: checkpoint.py imported datasets.py at the top, datasets.py imported checkpoint.py in main.
    graph = {"checkpoint": {"datasets", "model"}, "datasets": {"checkpoint", "model"}, "model": set()}
    assert find_cycle(graph) == ["checkpoint", "datasets", "checkpoint"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"checkpoint": {"model"}, "datasets": {"checkpoint", "model"}, "model": set()}) is None


def test_common_modules_import_each_other_without_a_cycle():
    graph = common_import_graph()
    assert {"checkpoint", "datasets", "model", "pretrain_cache"} <= set(graph)  # the walk read the real files
    assert "checkpoint" in graph["datasets"]  # the function-level import of its --checkpoint command is seen
    assert find_cycle(graph) is None, f"import cycle in common/: {' -> '.join(find_cycle(graph))}"


def test_checkpoint_files_know_only_the_model():
    """Checkpoint files need the model to rebuild it, nothing else of common/: the pretraining cache, which needs
    the datasets, lives in pretrain_cache.py."""
    assert common_import_graph()["checkpoint"] == {"model"}
