"""The package's shape: one import package, ``irmap``, and a core that imports no node kind."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("framework", "plugins", "sim_pybullet", "learners_onnx", "benchmarks")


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


def source_copy(tmp_path: Path) -> Path:
    """The repository's sources in a folder of the test's own: a build writes its egg-info and build folder there,
    not into the repository, where a session of another test (its cwd on the import path) would read them
    half-written."""
    dst = tmp_path / "src"
    shutil.copytree(REPO, dst, ignore=shutil.ignore_patterns(".git", ".venv", "out", "build", "*.egg-info",
                                                             "node_modules", "__pycache__", ".pytest_cache"))
    return dst


def test_the_wheel_holds_one_import_package_named_irmap(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path), str(source_copy(tmp_path))], capture_output=True, text=True,
                           timeout=300)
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


def test_the_wheel_alone_runs_the_demo_from_an_empty_folder(tmp_path):
    """Built, installed without the source tree into a fresh venv (its dependencies taken from this one), it finds
    its shipped manifest by name, and the manifest its worlds, range model and models beside it."""
    import site
    import venv

    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(wheels), str(source_copy(tmp_path))], capture_output=True, text=True,
                           timeout=300)
    assert built.returncode == 0, built.stderr
    env_dir = tmp_path / "fresh"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    [wheel] = wheels.glob("irmap-*.whl")
    installed = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                               capture_output=True, text=True, timeout=300)
    assert installed.returncode == 0, installed.stderr
    fresh_site = subprocess.run([str(py), "-c", "import site; print(site.getsitepackages()[0])"],
                                capture_output=True, text=True).stdout.strip()
    # the dependencies (zenoh, pybullet, onnxruntime, rerun...) from this venv, not its editable irmap: a path
    # line adds a folder without running the .pth files in it
    Path(fresh_site, "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {"PATH": f"{env_dir / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path), "CI": "1",
           "IRMAP_STATE_DIR": str(tmp_path / "registry")}
    where = subprocess.run([str(py), "-c", "import irmap.framework, sys; print(irmap.framework.__file__); "
                                           "print(sorted(m for m in sys.modules if m.split('.')[0] == 'framework'))"],
                           capture_output=True, text=True, cwd=empty, env=env)
    assert where.stdout.splitlines() == [str(Path(fresh_site, "irmap", "framework", "__init__.py")), "[]"], where.stderr
    irmap = str(env_dir / "bin" / "irmap")
    listed = subprocess.run([irmap, "examples"], capture_output=True, text=True, cwd=empty, env=env, timeout=120)
    assert listed.returncode == 0 and listed.stdout.split()[0:1] == ["compare"], listed.stdout + listed.stderr
    run = subprocess.run([irmap, "launch", "demo", "--set", "sim.duration_s=3", "--out", "out"],
                         capture_output=True, text=True, cwd=empty, env=env, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "scans published 188; classic: integrated 188, lost 0" in run.stdout
    assert {p.name for p in (empty / "out" / "maps").glob("*.npz")} == {"classic.npz", "nn.npz", "nn_plus.npz", "refined_plus.npz"}


#: Which group each module belongs to: the core, the shared mapping core, the node kinds (each with its helper
#: modules), the model library and offline tools, the CLI commands of the kinds, the benchmarks.
GROUPS = {
    "irmap.framework.mapping": "mapping",
    "irmap.framework": "core",
    "irmap.plugins.grid": "kind grid", "irmap.plugins.map_image": "kind grid",
    "irmap.plugins.classic": "kind classic", "irmap.plugins.classic_ism": "kind classic",
    "irmap.plugins.onnx_learner": "kind onnx_learner", "irmap.plugins.onnx_swap": "kind onnx_learner",
    "irmap.plugins.rerun_logger": "kind rerun", "irmap.plugins.rerun_view": "kind rerun",
    "irmap.plugins.rerun_cli": "kind rerun",
    "irmap.plugins.ros2_bridge": "kind ros2_bridge", "irmap.plugins.ros2_wire": "kind ros2_bridge",
    "irmap.sim_pybullet.node": "kind sim", "irmap.sim_pybullet.simulation": "kind sim",
    "irmap.sim_pybullet.robot": "kind sim", "irmap.sim_pybullet.sensors": "kind sim",
    "irmap.sim_pybullet.controller": "kind sim",
    "irmap.sim_pybullet.cli": "tools", "irmap.sim_pybullet.calibrate": "tools",
    "irmap.plugins.map_cli": "tools", "irmap.plugins.swap_cli": "tools", "irmap.plugins.ros2_export": "tools",
    "irmap.learners_onnx.contract": "models", "irmap.learners_onnx.features": "models",
    "irmap.learners_onnx.ism": "models", "irmap.learners_onnx.stage": "models",
    "irmap.learners_onnx": "tools",
    "irmap.benchmarks": "benchmarks",
}


def group_of(module: str) -> str | None:
    best = max((g for g in GROUPS if module == g or module.startswith(g + ".")), key=len, default=None)
    return GROUPS[best] if best else None


def module_of(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["irmap", *parts])


def group_edges() -> set[tuple[str, str]]:
    edges = set()
    for p in sources(*PACKAGES, "benchmarks"):
        src = group_of(module_of(p))
        for _line, mod in imports_of(p):
            dst = group_of(mod)
            if src and dst and src != dst:
                edges.add((src, dst))
    return edges


def test_no_node_kind_imports_another_and_the_drawing_is_the_code():
    """Node kinds side by side on the shared core: none imports another; docs/architecture.md draws exactly
    these imports (regenerate the block from :func:`group_edges` when they change)."""
    edges = group_edges()
    assert sorted((a, b) for a, b in edges if a.startswith("kind ") and b.startswith("kind ")) == []
    assert not any(a in ("core", "mapping") and b not in ("core", "mapping") for a, b in edges)
    assert ("mapping", "core") in edges and ("core", "mapping") in edges  # the core reads robots and worlds
    doc = (REPO / "docs/architecture.md").read_text()
    block = doc.split("<!-- imports: generated -->")[1].split("```mermaid")[1].split("```")[0]
    drawn = {tuple(x.strip().strip('"') for x in line.split("-->")) for line in block.splitlines() if "-->" in line}
    assert drawn == edges


def test_test_modules_have_basenames_of_their_own():
    """The test folders are not packages: two test files of one basename collide when collected in one run."""
    names = [p.name for p in (REPO / "tests").rglob("test_*.py") if "node_modules" not in p.parts]
    assert sorted({n for n in names if names.count(n) > 1}) == []
