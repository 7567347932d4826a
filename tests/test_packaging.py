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
