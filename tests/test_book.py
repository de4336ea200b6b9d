"""The book builds offline with warnings as errors, every chapter is there, and every figure a page
references is present in the HTML (a build into a temporary directory, smoke preset ``tiny``)."""

import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest
import yaml

from znsac import book

REPO = Path(__file__).resolve().parents[1]
CHAPTERS = ["book/index", "book/intro", "book/method", "book/data", "book/results", "notebooks/table1",
            "notebooks/figure2", "book/ablations", "notebooks/ablation", "notebooks/rho_sweep",
            "notebooks/gradient_sign", "book/findings", "book/reproducing", "book/api"]
#: Pages that must show at least one figure.
WITH_FIGURES = ["notebooks/figure2", "notebooks/ablation", "notebooks/rho_sweep", "notebooks/gradient_sign"]


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.tables = [], 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img" and a.get("src"):
            self.images.append(a["src"])
        if tag == "table":
            self.tables += 1


def page_refs(html_file: Path) -> _Refs:
    p = _Refs()
    p.feed(html_file.read_text(encoding="utf-8"))
    return p


def toc_files() -> list[str]:
    toc = yaml.safe_load((REPO / "_toc.yml").read_text())
    out = [toc["root"]]

    def walk(entries):
        for e in entries or []:
            out.append(e["file"])
            walk(e.get("sections"))

    walk(toc.get("chapters"))
    return out


def test_toc_has_every_chapter_of_the_issue():
    assert toc_files() == CHAPTERS


@pytest.fixture(scope="module")
def repo_table1():
    """``data/table1.csv``'s bytes before the build (None where the checkout has none)."""
    path = REPO / "data" / "table1.csv"
    return path.read_bytes() if path.is_file() else None


@pytest.fixture(scope="module")
def built(tmp_path_factory, repo_table1):  # repo_table1 first: its bytes are read before the build
    out = tmp_path_factory.mktemp("book")
    env = {**os.environ, "ZNSAC_SMOKE_PRESET": os.environ.get("ZNSAC_SMOKE_PRESET", "tiny"),
           "ZNSAC_TABLE1_CSV": str(out / "table1.csv")}  # the table notebook's CSV, kept out of the repo
    env.pop("MPLBACKEND", None)  # the kernel's inline backend draws the figures; Agg would drop them
    cmd = [str(Path(sys.executable).with_name("jupyter-book")), "build", str(REPO), "-W", "-n", "--keep-going",
           "--path-output", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=1500)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, "jupyter-book build failed:\n" + "\n".join(
        line for line in log.splitlines() if "WARNING" in line or "ERROR" in line or "Error" in line)[-8000:]
    return out / "_build" / "html"


@pytest.mark.slow
def test_every_chapter_is_built(built):
    for doc in CHAPTERS:
        assert (built / f"{doc}.html").is_file(), doc


@pytest.mark.slow
def test_every_image_a_page_references_is_in_the_html(built):
    pages = sorted(built.rglob("*.html"))
    assert pages
    checked = 0
    for page in pages:
        for src in page_refs(page).images:
            url = urlparse(src)
            if url.scheme == "data":
                continue
            assert not url.scheme and not url.netloc, f"{page.relative_to(built)}: external image {src}"
            target = (page.parent / unquote(url.path)).resolve()
            assert target.is_file() and target.stat().st_size > 0, f"{page.relative_to(built)}: missing {src}"
            checked += 1
    assert checked >= len(WITH_FIGURES)


@pytest.mark.slow
@pytest.mark.parametrize("doc", WITH_FIGURES)
def test_figure_pages_show_figures(built, doc):
    refs = page_refs(built / f"{doc}.html")
    assert any(src.endswith((".png", ".svg", ".jpg")) for src in refs.images), f"{doc}: no figure"


@pytest.mark.slow
def test_the_build_writes_table1_csv_outside_the_repo(repo_table1, built):
    """The table notebook writes its CSV where ``$ZNSAC_TABLE1_CSV`` says; the committed
    ``data/table1.csv`` is left as it was (``make book`` is what rewrites it)."""
    written = built.parents[1] / "table1.csv"
    assert written.is_file() and written.read_text().startswith("algo,dataset,source,")
    path = REPO / "data" / "table1.csv"
    assert (path.read_bytes() if path.is_file() else None) == repo_table1


@pytest.mark.slow
def test_table1_page_shows_the_table_and_passes_its_checks(built):
    page = built / "notebooks" / "table1.html"
    text = page.read_text(encoding="utf-8")
    assert page_refs(page).tables >= 2
    assert "every number shown equals the one recomputed from the run records" in text


@pytest.mark.slow
def test_smoke_pages_say_so(built):
    """Without study records every results page carries the smoke banner."""
    has_records = any((REPO / "data" / "results").rglob("done.json")) if (REPO / "data" / "results").exists() else False
    for doc in ("notebooks/table1", "notebooks/figure2", "notebooks/ablation"):
        text = (built / f"{doc}.html").read_text(encoding="utf-8")
        if not has_records:
            assert "Smoke run, not study results" in text, doc


@pytest.mark.slow
def test_findings_glue_resolved(built):
    text = (built / "book" / "findings.html").read_text(encoding="utf-8")
    assert "No key" not in text and "IPython.core.display" not in text
    # a glued value: the largest difference between printed eq (4) and the exact gradient
    assert re.search(r"differ by up to\s*<code[^>]*><span[^>]*>\d+\.\d+</span>", text)


@pytest.mark.slow
def test_reproducing_shows_the_compute_of_the_runs(built):
    """The compute table is filled whatever the page order (it reads, or makes, Table 1's runs)."""
    text = (built / "book" / "reproducing.html").read_text(encoding="utf-8")
    source, records = book.all_records()  # the committed study records, or (none) Table 1's smoke set
    algos = {r.config["algo"] for r in records}
    assert algos and (source == "study" or algos == {"td3_bc", "sac_bc", "znsac_bc"})
    for algo in algos:
        assert f"<td>{book.ALGO_LABELS[algo]}</td>" in text, algo


def test_every_module_is_on_the_api_page():
    """As rlax's docs: a module of the library missing from the API reference fails the tests."""
    api = (REPO / "book" / "api.md").read_text()
    modules = sorted(p.stem for p in (REPO / "znsac").glob("*.py") if p.stem != "__init__")
    missing = [m for m in modules if f".. automodule:: znsac.{m}\n" not in api]
    assert not missing, f"add to book/api.md: {', '.join('znsac.' + m for m in missing)}"


def test_make_book_rebuilds_every_page():
    """Sphinx re-reads only changed sources by default, so a page whose notebook is unchanged would keep
    the numbers of older run records (and the findings page their glue): ``make book`` passes ``--all``."""
    recipe = [line for line in (REPO / "Makefile").read_text().splitlines() if "jupyter-book build" in line]
    assert recipe and all(" --all " in line for line in recipe), recipe
