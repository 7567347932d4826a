"""An installed package (not only a checkout) finds pipelines/ and schemas/."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_wheel_ships_pipelines_and_schemas(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(REPO)],
        capture_output=True, text=True,
    )
    assert out.returncode == 0, out.stderr
    wheel = next(tmp_path.glob("geohat_data-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("geohat_data/pipelines/embodiments/fetch_mshab.yaml",
                     "geohat_data/pipelines/layouts/geohat_v1.yaml",
                     "geohat_data/schemas/dataset.schema.json",
                     "geohat_data/schemas/embodiment.schema.json"):
        assert required in names, f"{required} missing from {wheel.name}"
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    # Run from an empty folder with only the installed copy on the path, so the checkout is not used.
    code = (
        "import geohat_data.resources as r, geohat_data.embodiment as e;"
        "print(r.schemas_dir()); print(e.Embodiment.load('fetch_mshab').action_dim)"
    )
    run = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(target)!r}); {code}"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    schemas, action_dim = run.stdout.split()
    assert Path(schemas).is_relative_to(target) and action_dim == "13"


def test_every_subpackage_is_listed() -> None:
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(REPO).parts)
        for p in (REPO / "geohat_data").rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"


def _requirements() -> list:
    import tomllib

    from packaging.requirements import Requirement

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    return [Requirement(d) for d in deps]


def test_dependencies_are_ranges_the_tested_versions_satisfy() -> None:
    """No exact pins (a researcher keeps their CUDA torch), and the environment the tests run in
    (the README's tested versions) lies inside every declared range."""
    from importlib.metadata import version

    for req in _requirements():
        assert not any(s.operator in ("==", "===") for s in req.specifier), f"{req}: pinned"
        if req.marker is None or req.marker.evaluate():
            installed = version(req.name)
            assert req.specifier.contains(installed, prereleases=True), (req, installed)


def test_zarr_follows_the_python_version() -> None:
    """zarr 3.1 on Python 3.11 (3.2 needs 3.12), a newer zarr 3 allowed on 3.12."""
    zarr = [r for r in _requirements() if r.name == "zarr"]
    for py, allows_32 in (("3.11", False), ("3.12", True)):
        applying = [r for r in zarr if r.marker is None or r.marker.evaluate({"python_version": py})]
        assert len(applying) == 1, (py, applying)
        assert applying[0].specifier.contains("3.1.6")
        assert applying[0].specifier.contains("3.2.0") is allows_32


def test_pip_resolves_the_declared_ranges_against_this_environment(tmp_path: Path) -> None:
    """pip's own resolver: installing the package here needs nothing but the package itself."""
    import json

    report = tmp_path / "report.json"
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--dry-run", "--no-build-isolation", "-q",
         "--report", str(report), str(REPO)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    names = [i["metadata"]["name"] for i in json.loads(report.read_text())["install"]]
    assert names == ["geohat-data"], names
