"""The documentation builds from the code with warnings as errors, and its API reference holds every export."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import granmpc

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    pytest.importorskip("mkdocstrings", reason="the docs extra is not installed")
    out = tmp_path_factory.mktemp("site")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith(("WARNING", "ERROR"))]
    assert r.returncode == 0 and not warnings, r.stderr[-4000:]
    return out


def test_every_page_of_the_docs_folder_is_built_and_in_the_navigation(site):
    pages = {p.relative_to(ROOT / "docs").with_suffix("") for p in (ROOT / "docs").rglob("*.md")}
    built = {p.parent.relative_to(site) for p in site.rglob("index.html")}
    missing = {p for p in pages if (p if p.name != "index" else p.parent) not in built}
    assert not missing, missing
    nav = (ROOT / "mkdocs.yml").read_text()
    unlisted = {str(p) for p in pages if f"{p}.md" not in nav}
    assert not unlisted, f"pages not in mkdocs.yml's nav: {sorted(unlisted)}"


def test_the_api_reference_documents_every_exported_name(site):
    html = "\n".join(p.read_text() for p in (site / "api").rglob("index.html"))
    anchors = set(re.findall(r'id="granmpc\.([A-Za-z0-9_.]+)"', html))
    leaves = {a.rsplit(".", 1)[-1] for a in anchors}
    missing = sorted(name for name in granmpc.__all__ if name not in leaves)
    assert not missing, f"exported but not in the API reference: {missing}"
    assert "Controller.step" in {a.split(".", 1)[-1] for a in anchors}
