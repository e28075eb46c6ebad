"""The package's shape: one import package, ``irmap``, and a core that imports no node kind."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("framework", "plugins", "sim_pybullet", "learners_onnx")


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in a Python file, relative ones left out."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.append((node.lineno, node.module))
    return out


def sources(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (REPO / f).rglob("*.py") if "node_modules" not in p.parts)


def test_the_wheel_holds_one_import_package_named_irmap(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    [wheel] = tmp_path.glob("irmap-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"irmap", wheel.name.split("-py3")[0] + ".dist-info"}
    assert "irmap/framework/cli.py" in names and "irmap/learners_onnx/models/nn.onnx" in names


def test_no_module_imports_a_bare_top_level_folder_name():
    """``framework`` etc. are folders of the repository, never import names: a straggler would load twice."""
    bad = [f"{p.relative_to(REPO)}:{line} imports {mod}" for p in sources(*PACKAGES, "tests")
           for line, mod in imports_of(p) if mod.split(".")[0] in PACKAGES]
    assert bad == []


def test_the_core_imports_no_node_kind_and_serving_no_training_stack():
    kinds = {f"irmap.{p}" for p in ("plugins", "sim_pybullet", "learners_onnx")}
    core = [f"{p.relative_to(REPO)}:{line} imports {mod}" for p in sources("framework")
            for line, mod in imports_of(p) if ".".join(mod.split(".")[:2]) in kinds]
    assert core == []
    training = {"torch", "sklearn", "skl2onnx", "onnx"}
    serving = [f"{p.relative_to(REPO)}:{line} imports {mod}" for p in sources("framework", "plugins")
               for line, mod in imports_of(p) if mod.split(".")[0] in training]
    assert serving == []


def test_version_is_the_distributions():
    from importlib.metadata import version

    out = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "--version"], capture_output=True, text=True,
                         timeout=60, cwd="/")
    assert out.returncode == 0 and out.stdout.strip() == f"irmap {version('irmap')}"
