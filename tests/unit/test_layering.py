"""The import layering of DESIGN.md, checked by parsing every module's imports."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "pipeline"

# Lower number = lower layer; a module may import only modules of a lower
# layer (or its own layer where listed as a peer-free stage set).
LAYER = {
    "errors": 0,
    "records": 1,
    "config": 1,
    "camera": 2,
    "video": 2,
    "storage": 2,
    "calibrate": 3,
    "segment": 3,
    "skeleton": 3.5,  # consumes the Segmentation record
    "stations": 3,
    "prbm": 3,
    "metrics": 3,
    "simulate": 4,
    "track": 4,
    "fit": 5,
    "report": 6,
    "rerun_log": 6,
    "synthetic": 6,
    "reference": 5,
    "runner": 7,
    "cli": 8,
}
ONLY_IMPORTED_BY = {"matplotlib": {"report"}, "rerun": {"rerun_log"}, "casadi": {"prbm", "simulate", "fit"}}


def imports_of(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            if node.module == "pipeline":
                names.update(f"pipeline.{alias.name}" for alias in node.names)
    return names


MODULES = sorted(p for p in PACKAGE.glob("*.py") if p.stem != "__init__")


def test_every_module_has_a_layer():
    assert {p.stem for p in MODULES} <= set(LAYER), "add new modules to LAYER"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.stem)
def test_imports_go_downward_only(path):
    for name in imports_of(path):
        if name.startswith("pipeline."):
            target = name.split(".")[1]
            if target == "__init__" or target not in LAYER:
                continue
            assert LAYER[target] < LAYER[path.stem] or target == "errors", f"{path.stem} imports {target}"
        top = name.split(".")[0]
        if top in ONLY_IMPORTED_BY:
            assert path.stem in ONLY_IMPORTED_BY[top], f"only {ONLY_IMPORTED_BY[top]} may import {top}"
