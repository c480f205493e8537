"""The documentation: the site builds with `mkdocs build --strict` (no broken links,
references or figures), its API reference lists every public name with its docstring,
and no page or docstring reads as a lab notebook."""

import ast
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import jaxdea

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    if importlib.util.find_spec("mkdocs") is None:
        from helpers import required_tool_missing

        required_tool_missing("mkdocs", 'install the docs extra: pip install -e ".[docs]"')
    out = tmp_path_factory.mktemp("site")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return out


def test_the_site_builds_strictly_with_every_page(site):
    for page in ("index.html", "getting-started/index.html", "model/index.html", "identification/index.html",
                 "reproduce/report/index.html", "notebooks/tuning/index.html", "changelog/index.html"):
        assert (site / page).stat().st_size > 5000, page
    assert "Keep a Changelog" in (site / "changelog/index.html").read_text()


def test_the_api_reference_lists_every_public_name_with_its_docstring(site):
    import griffe

    pages = "\n".join(p.read_text() for p in (site / "api").glob("*/index.html"))
    listed = set(re.findall(r'id="jaxdea\.(\w+)"', pages))
    missing = sorted(set(jaxdea.__all__) - listed)
    assert not missing, f"not in the API reference: {missing}"
    package = griffe.load("jaxdea", search_paths=[str(ROOT)], resolve_aliases=True)
    undocumented = [n for n in jaxdea.__all__ if not (package[n].docstring and package[n].docstring.value.strip())]
    assert not undocumented, f"public names without a docstring: {undocumented}"


def test_all_names_the_public_api():
    public = {n for n, v in vars(jaxdea).items()
              if not n.startswith("_") and getattr(v, "__module__", "jaxdea").startswith("jaxdea")
              and not (type(v).__name__ == "module" and n not in ("units", "constants"))}
    public -= {"importlib", "jax"}
    assert set(jaxdea.__all__) == public, (set(jaxdea.__all__) ^ public)


# phrases of a lab notebook: development history, issue numbers, commit hashes
HISTORY = [
    r"\bprevious (release|version|default|code)\b", r"\b(this|last|next) release\b", r"\bearlier (version|release)s?\b",
    r"\bissue\s*#?\d+", r"(?<![\w&])#\d{1,4}\b", r"\bcommit\b", r"\bsince v?\d+\.\d+",
    r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", r"\bno longer\b", r"\bused to (be|have|run|take)\b",
    r"\bwas tried\b", r"\bbefore this (change|session)\b",
]


def _docstrings(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                yield getattr(node, "name", path.name), doc


def test_no_development_history_in_readme_docs_or_docstrings():
    texts = [("README.md", (ROOT / "README.md").read_text())]
    texts += [(str(p.relative_to(ROOT)), p.read_text()) for p in (ROOT / "docs").rglob("*.md")]
    for path in sorted((ROOT / "jaxdea").glob("*.py")):
        texts += [(f"{path.name}:{name}", doc) for name, doc in _docstrings(path)]
        texts += [(f"{path.name} (comment)", "\n".join(re.findall(r"#.*", path.read_text())))]
    hits = [(where, m.group(0)) for where, text in texts for pat in HISTORY
            for m in re.finditer(pat, text, flags=re.IGNORECASE)]
    assert not hits, hits


@pytest.mark.parametrize("old, new", [("cost30", "tracking_cost"), ("fig14_sweep", "one_at_a_time_sweep"),
                                      ("RateLimitedStep", "rate_limited_step")])
def test_renamed_names_still_work_with_a_deprecation_warning(old, new):
    with pytest.warns(DeprecationWarning, match=new):
        assert getattr(jaxdea, old) is getattr(jaxdea, new)
    with pytest.raises(AttributeError, match="no_such_name"):
        jaxdea.no_such_name  # noqa: B018
