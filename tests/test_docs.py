"""The documentation site: it builds with warnings as errors, every internal link and anchor resolves, every public
name has its API entry, and the home page and an API page render in headless Chromium (Debian's ``chromium``).

The site is built once into pytest's cache (about 25 s) and again when anything it reads changes. The browser test
is ``slow``: it needs a browser, which CI installs (``.ci/run``) and a user's machine may not have.
"""

import hashlib
import importlib
import inspect
import os
import pkgutil
import re
import shutil
import subprocess
import sys
import zlib
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import documents
import matplotlib.image
import pytest
import yaml

from tools.griffe_sphinx_roles import plain

ROOT = documents.ROOT
PACKAGES = ("pam_envs", "controllers", "training", "pam_cli")


def site_inputs() -> list[Path]:
    """The files a site build reads: its config, its pages and the sources mkdocstrings documents."""
    sources = [ROOT / "mkdocs.yml", ROOT / "tools" / "griffe_sphinx_roles.py"]
    sources += [path for path in (ROOT / "docs").rglob("*") if path.is_file()]
    sources += [path for package in PACKAGES for path in (ROOT / package).rglob("*.py")]
    return sorted(sources)


@pytest.fixture(scope="session")
def site(request):
    """The built site, kept in pytest's cache under a hash of everything the build reads: CI's fast and slow runs
    build it once, and any change to a page, the config or a docstring builds it again."""
    digest = hashlib.sha256()
    for path in site_inputs():
        digest.update(path.relative_to(ROOT).as_posix().encode() + b"\0" + path.read_bytes())
    folder = request.config.cache.mkdir(f"site-{digest.hexdigest()[:16]}")
    if (folder / "index.html").is_file():
        return folder
    for stale in folder.parent.glob("site-*"):  # the builds of earlier inputs: about 12 MB each
        if stale != folder:
            shutil.rmtree(stale)
    environment = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(folder)],
        cwd=ROOT, capture_output=True, text=True, env=environment, timeout=600,
    )  # fmt: skip
    if result.returncode != 0:
        shutil.rmtree(folder)
    assert result.returncode == 0, result.stderr[-3000:]
    return folder


class Page(HTMLParser):
    """The links, image sources and element ids of one HTML page."""

    def __init__(self) -> None:
        super().__init__()
        self.targets: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if attributes.get("id"):
            self.ids.add(attributes["id"])
        for key in ("href", "src"):
            if attributes.get(key):
                self.targets.append(attributes[key])


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def internal(target: str) -> bool:
    parts = urlsplit(target)
    return not parts.scheme and not parts.netloc and not target.startswith(("mailto:", "javascript:"))


def broken_links(site: Path) -> list[str]:
    pages = {path: parse(path) for path in site.rglob("*.html")}
    broken = []
    for path, page in pages.items():
        for target in filter(internal, page.targets):
            parts = urlsplit(target)
            base = site if parts.path.startswith("/") else path.parent  # 404.html links from the site's root
            resolved = (base / unquote(parts.path).lstrip("/")).resolve() if parts.path else path
            if resolved.is_dir():
                resolved = resolved / "index.html"
            if not resolved.exists():
                broken.append(f"{path.relative_to(site)} -> {target}")
            elif parts.fragment and resolved.suffix == ".html":
                ids = pages[resolved].ids if resolved in pages else parse(resolved).ids
                if unquote(parts.fragment) not in ids:
                    broken.append(f"{path.relative_to(site)} -> {target} (no such anchor)")
    return broken


def test_the_site_builds_with_warnings_as_errors_and_no_internal_link_is_broken(site):
    assert (site / "index.html").is_file() and (site / "api" / "mpc.html").is_file()
    assert len(list(site.rglob("*.html"))) >= 25
    assert broken_links(site) == []


def test_the_api_pages_show_no_raw_sphinx_role(site):
    raw = {
        path.name: len(re.findall(r":(?:class|func|meth|mod|data|attr):", path.read_text()))
        for path in (site / "api").glob("*.html")
    }
    assert len(raw) == 9 and set(raw.values()) == {0}, raw


def test_a_role_becomes_a_code_span():
    assert plain("see :class:`MPCPolicy` and :meth:`~controllers.saved.save_agent`.") == "see `MPCPolicy` and `save_agent`."
    assert plain(":data:`controllers.CONTROLLERS`") == "`controllers.CONTROLLERS`"


def test_the_link_check_finds_a_broken_link(site, tmp_path):
    copy = tmp_path / "site"
    shutil.copytree(site, copy)
    (copy / "security.html").unlink()
    (copy / "ray.html").write_text((copy / "ray.html").read_text().replace('id="', 'id="x-', 1))
    broken = broken_links(copy)
    assert any(line.endswith("-> security.html") for line in broken), broken[:5]


def inventory(site: Path) -> set[str]:
    """The names in the site's ``objects.inv`` (Sphinx's inventory format, which mkdocstrings writes)."""
    data = (site / "objects.inv").read_bytes()
    header_end = 0
    for _ in range(4):  # four comment lines, then zlib
        header_end = data.index(b"\n", header_end) + 1
    text = zlib.decompress(data[header_end:]).decode()
    return {line.split(" ", 1)[0] for line in text.splitlines() if line}


def public_modules() -> list[str]:
    names = []
    for package in PACKAGES:
        module = importlib.import_module(package)
        names.append(package)
        for info in pkgutil.walk_packages(module.__path__, f"{package}."):
            if not any(part.startswith("_") for part in info.name.split(".")):
                names.append(info.name)
    return names


def test_every_public_name_has_an_api_entry(site):
    documented = inventory(site)
    missing = []
    for name in public_modules():
        module = importlib.import_module(name)
        for member in getattr(module, "__all__", []):
            value = getattr(module, member)
            home = getattr(value, "__module__", None) if inspect.isclass(value) or inspect.isfunction(value) else None
            where = {f"{name}.{member}"} | ({f"{home}.{member}"} if home else set())
            if not where & documented:
                missing.append(f"{name}.{member}")
    assert missing == []
    assert {"controllers.mpc.linear.MPCPolicy.from_env", "controllers.LinearPolicy.predict"} <= documented


def test_every_page_a_user_reads_is_in_the_navigation():
    navigation = (ROOT / "mkdocs.yml").read_text()
    # Files the site leaves out (mkdocs.yml's exclude_docs: what a script writes beside a page) are not pages.
    excluded = set(yaml.safe_load(navigation.split("\nplugins:")[0].split("theme:")[0]).get("exclude_docs", "").split())
    pages = [path.relative_to(ROOT / "docs").as_posix() for path in (ROOT / "docs").rglob("*.md")]
    assert "exo/tracking.md" in excluded
    assert [page for page in pages if f": {page}" not in navigation and page not in excluded] == []


def test_the_readme_is_a_front_door():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    for command in ('pip install torch --index-url https://download.pytorch.org/whl/cpu', 'python evaluate.py',
                    'pip install -e ".[dev]" && python -m pytest -m "not slow"', "mkdocs serve"):  # fmt: skip
        assert command in readme, command
    # The CPU wheel index comes before the project machines' one-liner.
    assert readme.index("download.pytorch.org/whl/cpu") < readme.index("torch==2.13.0")
    for link in re.findall(r"\]\(([^)#]+)\)", readme):
        assert (ROOT / link).exists(), link


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return name
    pytest.fail("the browser test needs Chromium: apt-get install chromium (Debian), as .ci/run does")


def render(url: str, *arguments: str) -> subprocess.CompletedProcess[str]:
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--window-size=1280,900"]
    return subprocess.run([chromium(), *flags, *arguments, url], capture_output=True, text=True, timeout=120)


@pytest.mark.slow
@pytest.mark.parametrize(("page", "heading"), [("index.html", "pam-envs"), ("api/mpc.html", "MPCPolicy")])
def test_a_page_renders_in_headless_chromium(site, page, heading, tmp_path):
    url = (site / page).as_uri()
    dom = render(url, "--dump-dom")
    assert dom.returncode == 0, dom.stderr[-2000:]
    title = re.search(r"<title>(.*?)</title>", dom.stdout, re.S)
    assert title and "pam-envs" in title.group(1)
    # Material's navigation, drawn: every section of mkdocs.yml's nav is a link in the rendered page.
    assert dom.stdout.count("md-nav__link") >= 25
    for section in ("Getting started", "Safety filter", "API reference"):
        assert section in dom.stdout
    assert re.search(rf"<h1[^>]*>.*?{heading}", dom.stdout, re.S) or re.search(rf'id="[^"]*{heading}"', dom.stdout)
    if page.startswith("api/"):
        assert 'id="controllers.mpc.linear.MPCPolicy"' in dom.stdout and "Parameters" in dom.stdout
    # The page drawn: a screenshot that is not blank (text and the header's colour on white).
    shot = tmp_path / "page.png"
    assert render(url, f"--screenshot={shot}").returncode == 0 and shot.is_file()
    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (900, 1280) and float(pixels[..., :3].std()) > 0.05
