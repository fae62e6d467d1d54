"""The installed layout: one import package, cagecap, built from the repository's folders."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FOLDERS = ("core", "detect", "acquire", "track", "synth", "server", "rig_configs")
OLD_IMPORT = re.compile(r"^\s*(from|import)\s+(core|detect|acquire|track|synth|server|rig_configs)\b", re.M)


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_every_package_folder_is_listed_and_mapped() -> None:
    st = _pyproject()["tool"]["setuptools"]
    folders = {str(p.parent.relative_to(REPO)).replace("/", ".")
               for top in FOLDERS for p in (REPO / top).rglob("__init__.py") if "__pycache__" not in p.parts}
    assert {"cagecap." + f for f in folders} == set(st["packages"])
    assert st["package-dir"] == {f"cagecap.{f}": f for f in FOLDERS}


def test_no_module_imports_the_folders_by_their_bare_names() -> None:
    # the repository root is on sys.path in tests: a bare `import track` would load a second copy
    bad = [f"{p.relative_to(REPO)}: {m.group(0).strip()}"
           for top in (*FOLDERS, "tests", "bench") for p in (REPO / top).rglob("*.py")
           for m in OLD_IMPORT.finditer(p.read_text())]
    assert bad == []


def test_wheel_holds_only_the_cagecap_package(tmp_path: Path) -> None:
    src = tmp_path / "src"  # a copy: setuptools builds in the source tree (build/)
    for name in (*FOLDERS, "pyproject.toml", "README.md"):
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(REPO / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(src)],
                   check=True, capture_output=True)
    (wheel,) = tmp_path.glob("cagecap-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"cagecap"}
    for must in ("cagecap/core/wire.py", "cagecap/server/static/index.html", "cagecap/rig_configs/viky.yaml",
                 "cagecap/track/fitting/model.py"):
        assert must in names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry).decode()
    assert "cagecap = cagecap.server.cli:main" in text and "synthetic = cagecap.synth.backend:make_source" in text


def _text_files() -> list[Path]:
    out = []
    for top in (*FOLDERS, "tests", "bench", "docs", ".ci"):
        out += [p for p in (REPO / top).rglob("*") if p.is_file() and p.suffix in (".py", ".md", ".sh", ".yaml", ".js",
                                                                                  ".html", ".toml", "")]
    return out + [REPO / "README.md", REPO / "pyproject.toml"]


def test_every_document_named_is_in_the_repository() -> None:
    # the design notes kept outside this repository, by name (spelled in parts so this file does not name them)
    names = "|".join(("method", "field" + "-notes", "style"))
    outside = re.compile(r"(?<![\w/-])(" + names + r")\.md|\.\." + "/" + "shared")
    named = re.compile(r"(?<![\w.-])docs/([\w./-]+\.md)")
    bad = []
    for p in _text_files():
        if "__pycache__" in p.parts:
            continue
        text = p.read_text(errors="replace")
        bad += [f"{p.relative_to(REPO)}: {m.group(0)}" for m in outside.finditer(text)]
        bad += [f"{p.relative_to(REPO)}: docs/{m.group(1)} is missing" for m in named.finditer(text)
                if not (REPO / "docs" / m.group(1)).is_file()]
    assert bad == []
