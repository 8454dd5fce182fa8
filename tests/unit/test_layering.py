"""The import layering of DESIGN.md, checked by parsing every module's imports (subpackages included).

A module may import only modules of a strictly lower layer, so the pure
stages, which share a layer, never import one another; the CLI may import
only jobs (and config, errors, the package's version); heavy libraries are
imported only where DESIGN.md says. The checker is tested on small package
trees made in the test, so that it is known to catch what it must.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "pipeline"

# Lower number = lower layer (DESIGN.md, "Layers"). "" is the package's own __init__ (its version). A
# subpackage's entry is its layer among the other modules; its parts sit below the entry, and an import
# across packages is judged by the packages' layers.
LAYERS = {
    "": -1,
    "errors": 0,
    "records": 1,
    "options": 1.5,  # declared bounds and the typed TOML loader
    "config": 2,
    "numerics": 3,  # shared numerical helpers, so that no stage imports another
    "track_kernels": 3,  # compiled per-pixel kernels of segment and skeleton (numpy and numba only)
    # boards: the pattern registry in a package, its parts below its entry
    "boards.pattern": 2.91,  # a pattern's registry entry, the detection record, BoardError
    "boards.grid": 2.92,  # corner refinement and labelling, shared by the full-grid patterns
    "boards.chessboard": 2.93,
    "boards.circles": 2.93,
    "boards.charuco": 2.94,  # over the chessboard's points and extent
    "boards": 3,  # the registry, BoardSpec, detect_board
    "board_toml": 3.5,  # board.toml, over the registry
    "camera_quality": 3.9,  # the calibration's uncertainty, model choice and coverage records
    "camera": 4,
    "camera_json": 4.5,  # camera.json and anchor.json
    "video": 4,
    "storage": 4,
    "tables": 4,
    # pure stages: peers, none imports another
    # calibrate is one stage in a package: its parts build on one another below its entry, and outside
    # the package they all count at the package's layer (5), as peers of the other stages
    "calibrate.fitting": 4.91,  # the fit record shared by the parts, poses, residuals
    "calibrate.views": 4.92,  # the board in every view, too-few-views messages
    "calibrate.selection": 4.92,  # outlier views, the distortion model by held-out error
    "calibrate.plane": 4.92,  # the plane view's pose and checks, the swing area
    "calibrate.uncertainty": 4.93,  # the intrinsics' and the plane mapping's uncertainty
    "calibrate.coverage": 4.93,  # cells over the image, the swing area's coverage
    "calibrate": 5,  # the stage's entry
    "segment": 5,
    "skeleton": 5,
    "stations": 5,
    "prbm": 5,
    "metrics": 5,
    "kinematics": 5,  # the whip's state from its stations: observed start, driven base angle
    "hub": 5,  # a driven base's angle from the motor's hub in the footage
    "simulate": 6,
    "pivot": 6.5,  # the pivot from the motion: the whip's centre of rotation, over segment/skeleton/stations
    "track": 7,
    "reference": 7,
    "fit_problem": 7.6,  # one order's model, integrator and objective, and the decade grid
    "fit_intervals": 7.7,  # Gauss-Newton covariances and 95 % intervals
    "fit_gauss_newton": 7.75,  # a joint fit's Gauss-Newton steps and the fit's resolution test
    "fit_refine": 7.8,  # IPOPT from the grid's best point
    "fit_start": 7.8,  # the model's start and a driven base's measured angle
    "fit_one": 7.9,  # the fit of one order: grid, IPOPT, result
    "fit_drive": 7.9,  # how far a driven fit's K_theta moves with its drive off by its uncertainty
    "fit": 8,  # sweeps and the damping-law study; the fit's public names
    "gates": 8.5,  # footage checks and result gates, over tracks and fits
    "study": 8.7,  # a study's table of videos and its results table across them, over fits and gates
    # the report: a package over matplotlib, its modules in the order they build on one another
    "report.paper": 9,
    "report.words": 9,
    "report.style": 9.05,
    "report.inputs": 9.1,
    "report.figures": 9.2,
    "report.render": 9.2,
    "report.comparison": 9.3,
    "report.text": 9.4,
    "report.sections": 9.5,
    "report.damping": 9.5,  # the damping-law study's section
    "report": 9.6,
    "rerun_log": 9,
    "board_scenes": 8.9,  # rendered calibration boards (ground truth)
    "synthetic": 9,
    "study_report": 9.7,  # study.html: figures across a study's videos, in the report's style
    "jobs": 10,
    "jobs.common": 10,
    "jobs.layout": 10,
    "jobs.lock": 10.5,
    "jobs.cache": 11,
    "jobs.frames": 11,
    "jobs.calibrate": 12,
    "jobs.simulate": 12,
    "jobs.synth": 12,
    "jobs.track": 13,
    "jobs.drive": 12.5,  # a driven base's angle: the encoder, the hub measured over the tracked frames
    "jobs.fit": 13,
    "jobs.report": 14,
    "jobs.process": 15,
    "jobs.study": 14,  # a study on disk: its table of videos read, its tables and report written
    "jobs.cluster": 15.5,  # Dask: a cluster and an Executor over it
    "jobs.video_task": 15.8,  # a study's video as one task on a Dask worker
    "jobs.batch": 16,
    # the CLI: shared helpers, then one module per subcommand, then the parser over them all
    "cli.common": 19,  # exit codes, warnings, option types, the config
    "cli.display": 19,  # progress bars and lines, a study's videos
    "cli.printing": 19.1,  # the printing of outcomes
    "cli.simulate": 19.5,
    "cli.calibrate": 19.5,
    "cli.synth": 19.5,
    "cli.track": 19.5,
    "cli.fit": 19.5,
    "cli.report": 19.5,  # report and view
    "cli.process": 19.5,
    "cli.batch": 19.5,
    "cli": 20,
    "cli.__main__": 21,  # python -m pipeline.cli
}
ONLY_IMPORTED_BY = {
    # study_report draws the figures across a study's videos: the report package stays one video's.
    "matplotlib": {"report.style", "report.figures", "study_report"},
    "rerun": {"rerun_log"},
    "casadi": {"prbm", "simulate", "fit_problem", "fit_refine"},
    "dask": {"jobs.cluster", "jobs.batch"},
    "distributed": {"jobs.cluster", "jobs.video_task", "jobs.batch"},
    "elastica": {"reference"},
    # the compiled kernels in one module (reference tunes pyelastica's own numba)
    "numba": {"track_kernels", "reference"},
}
CLI_MAY_IMPORT = ("", "config", "errors", "jobs")  # and anything inside jobs, and the CLI's own modules


def module_name(path: Path, root: Path) -> str:
    """Dotted name of a module inside the package rooted at ``root`` ("" for the package itself)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, root: Path, package: str) -> set[str]:
    """Every module ``path`` imports, relative imports resolved: package-relative dotted names for the
    package's own modules (and each ``from x import y`` also as ``x.y``), absolute names for others."""
    this = module_name(path, root)
    is_package = path.name == "__init__.py"
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = this.split(".") if this else []
                base = base if is_package else base[:-1]
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                absolute = ".".join([package, *base, *([node.module] if node.module else [])])
            else:
                absolute = node.module or ""
            names.add(absolute)
            names.update(f"{absolute}.{alias.name}" for alias in node.names)
    own = {
        n.removeprefix(package).removeprefix(".")
        for n in names
        if n == package or n.startswith(package + ".")
    }
    return own | {f"!{n}" for n in names if not (n == package or n.startswith(package + "."))}


def known_module(name: str, layers: dict[str, float]) -> str | None:
    """The longest registered module that ``name`` is or is inside (``x.y`` from ``from x import y``)."""
    parts = name.split(".") if name else []
    for end in range(len(parts), -1, -1):
        candidate = ".".join(parts[:end])
        if candidate in layers:
            return candidate
    return None


def package_of(name: str) -> str:
    """The top-level module or package ``name`` is inside ("" for the package itself)."""
    return name.split(".")[0]


def outside_package(this: str, target: str) -> bool:
    """Whether ``target`` lies outside the top-level package of ``this``."""
    return package_of(this) != package_of(target)


def violations(
    root: Path,
    package: str,
    layers: dict[str, float],
    only_imported_by: dict[str, set[str]],
    cli_may_import: tuple[str, ...],
) -> list[str]:
    """Every breach of the layering in the package at ``root``, as readable lines."""
    found = []
    for path in sorted(root.rglob("*.py")):
        this = module_name(path, root)
        if this not in layers:
            found.append(f"{this or package}: has no layer")
            continue
        names = imported_modules(path, root, package)
        libraries = {name[1:].split(".")[0] for name in names if name.startswith("!")}
        for top in sorted(libraries & set(only_imported_by)):
            if this not in only_imported_by[top]:
                found.append(f"{this}: imports {top}, which only {sorted(only_imported_by[top])} may")
        targets = {known_module(name, layers) for name in names if not name.startswith("!")}
        for target in sorted(t for t in targets if t is not None):
            if target == this or (target and this.startswith(target + ".")):
                continue  # the module's own package
            if layers[target] >= layers[this]:
                found.append(f"{this} (layer {layers[this]}) imports {target} (layer {layers[target]})")
            elif outside_package(this, target) and layers[package_of(target)] >= layers[package_of(this)]:
                # Across packages a module counts at its package's layer: a stage split into a package
                # stays a peer of the other stages.
                found.append(
                    f"{this} (in {package_of(this)}, layer {layers[package_of(this)]}) imports {target} "
                    f"(in {package_of(target)}, layer {layers[package_of(target)]})"
                )
            if package_of(this) == "cli" and not any(
                target == a or package_of(target) in ("jobs", "cli") for a in cli_may_import
            ):
                found.append(f"{this}: imports {target}; the CLI calls jobs only")
    return found


def package_violations() -> list[str]:
    return violations(PACKAGE, "pipeline", LAYERS, ONLY_IMPORTED_BY, CLI_MAY_IMPORT)


def test_every_module_has_a_layer():
    missing = [v for v in package_violations() if v.endswith("has no layer")]
    assert not missing, "add new modules to LAYERS (and to DESIGN.md): " + "; ".join(missing)


def test_the_package_follows_its_layers():
    assert package_violations() == []


# ---------------------------------------------------------------- the checker catches what it must

TOY_LAYERS = {
    "": -1,
    "errors": 0,
    "metrics": 5,
    "segment": 5,
    "calib.fitting": 4.9,
    "calib": 5,
    "runner": 7,
    "jobs": 10,
    "jobs.track": 12,
    "cli.fit": 19.5,
    "cli": 20,
}


def toy_package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "toy"
    for name, text in {"__init__.py": "", "errors.py": "", "jobs/__init__.py": "", **files}.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def toy_violations(root: Path) -> list[str]:
    return violations(root, "toy", TOY_LAYERS, {"casadi": {"metrics"}}, CLI_MAY_IMPORT)


def test_a_clean_toy_package_passes(tmp_path):
    root = toy_package(
        tmp_path,
        {
            "metrics.py": "from . import errors\nfrom toy.errors import X\n",
            "segment.py": "import casadi_free\n",
            "runner.py": "from .metrics import f\n",
            "jobs/track.py": "from ..runner import g\nfrom . import common_free\n",
            "cli.py": "from toy.jobs.track import run\nfrom toy import errors\n",
        },
    )
    assert toy_violations(root) == []


@pytest.mark.parametrize(
    "text",
    ["from . import runner\n", "from .runner import g\n", "import toy.runner\n", "from toy import runner\n"],
)
def test_an_upward_import_is_caught_absolute_or_relative(tmp_path, text):
    root = toy_package(tmp_path, {"metrics.py": text, "runner.py": ""})
    assert toy_violations(root) == ["metrics (layer 5) imports runner (layer 7)"]


@pytest.mark.parametrize("text", ["from ..runner import g\n", "from toy.cli import main\n"])
def test_a_module_in_a_subpackage_is_checked(tmp_path, text):
    root = toy_package(tmp_path, {"runner.py": "", "cli.py": "", "jobs/track.py": text})
    found = toy_violations(root)
    if "runner" in text:
        assert found == []  # jobs (12) may import runner (7)
    else:
        assert found == ["jobs.track (layer 12) imports cli (layer 20)"]


def test_importing_into_a_subpackage_from_below_is_caught(tmp_path):
    root = toy_package(tmp_path, {"runner.py": "from .jobs.track import run\n", "jobs/track.py": ""})
    assert toy_violations(root) == ["runner (layer 7) imports jobs.track (layer 12)"]


def test_stages_of_one_layer_do_not_import_each_other(tmp_path):
    root = toy_package(tmp_path, {"metrics.py": "", "segment.py": "from toy.metrics import f\n"})
    assert toy_violations(root) == ["segment (layer 5) imports metrics (layer 5)"]


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        (
            {"calib/fitting.py": "from toy.segment import f\n"},
            "calib.fitting (layer 4.9) imports segment (layer 5)",
        ),
        (
            {"segment.py": "from toy.calib.fitting import f\n"},
            "segment (in segment, layer 5) imports calib.fitting (in calib, layer 5)",
        ),
        (
            {"calib/__init__.py": "from .fitting import f\n", "calib/fitting.py": "from .. import errors\n"},
            None,
        ),
    ],
)
def test_a_stage_split_into_a_package_stays_a_peer(tmp_path, files, expected):
    root = toy_package(tmp_path, {"calib/__init__.py": "", "calib/fitting.py": "", **files})
    assert toy_violations(root) == ([] if expected is None else [expected])


def test_the_cli_may_call_only_jobs(tmp_path):
    root = toy_package(tmp_path, {"runner.py": "", "cli.py": "from toy.runner import run\n"})
    assert toy_violations(root) == ["cli: imports runner; the CLI calls jobs only"]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("from toy.runner import run\n", ["cli.fit: imports runner; the CLI calls jobs only"]),
        ("from toy.jobs.track import run\nfrom toy import errors\n", []),
    ],
)
def test_a_cli_split_into_modules_still_calls_only_jobs(tmp_path, text, expected):
    root = toy_package(
        tmp_path, {"runner.py": "", "cli/__init__.py": "from .fit import run\n", "cli/fit.py": text}
    )
    assert toy_violations(root) == expected


def test_a_heavy_library_outside_its_module_is_caught(tmp_path):
    root = toy_package(tmp_path, {"metrics.py": "import casadi\n", "segment.py": "from casadi import MX\n"})
    assert toy_violations(root) == ["segment: imports casadi, which only ['metrics'] may"]


def test_an_unregistered_module_is_caught(tmp_path):
    root = toy_package(tmp_path, {"extra.py": ""})
    assert toy_violations(root) == ["extra: has no layer"]
