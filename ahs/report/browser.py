"""Check a written report in a real browser (headless Chromium), and export it.

:func:`check_html` answers "does this file show everything on its own?": it loads a
temporary copy of the page, moved into an empty temporary folder, so that anything
the page needs besides itself (a relative image, a file next to it) is missing
exactly as it would be for someone who received only the html file.  A small
checker script appended to the copy waits for the ``load`` event and then counts
the images that really decoded (``complete && naturalWidth > 0``) and checks every
link: ``#id`` must name an element of the page, ``data:`` is fine, anything else
(http, file, relative) is broken for a self-contained report.  The result goes into
a ``<pre id="ahs-check">`` element, which ``chromium --dump-dom`` prints with the
rest of the page after load.

Chromium here runs as root in a container, so it needs ``--no-sandbox``; every run
gets its own throw-away profile (``--user-data-dir``) so that runs never share state
or leave files in the home folder.
"""

from __future__ import annotations

import html as html_lib
import json
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ahs.io.atomic import atomic_path
from ahs.report.html import set_default_mode

__all__ = ["CHROMIUM_NAMES", "CheckResult", "find_chromium", "check_html", "screenshot",
           "print_pdf", "BrowserError"]

#: Executable names tried, in order, on ``PATH``.
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
#: id of the element the checker writes its JSON result into.
CHECK_ID = "ahs-check"

# Plain ES5 so that it runs in any Chromium; no network, no timers.  Image srcs are
# reported as short prefixes (a data URI can be megabytes long).
_CHECKER_JS = """
<script>
(function () {
  function run() {
    var imgs = Array.prototype.slice.call(document.images);
    var loaded = 0, brokenImages = [];
    imgs.forEach(function (im) {
      var src = im.getAttribute("src") || "";
      var ok = im.complete && im.naturalWidth > 0;
      if (ok) { loaded += 1; }
      if (!ok || src.slice(0, 5).toLowerCase() !== "data:") {
        brokenImages.push(src.slice(0, 80));
      }
    });
    var links = Array.prototype.slice.call(document.querySelectorAll("a[href]"));
    var brokenLinks = [];
    links.forEach(function (a) {
      var href = a.getAttribute("href");
      if (href.charAt(0) === "#") {
        var id = href.slice(1);
        try { id = decodeURIComponent(id); } catch (e) {}
        if (!id || !document.getElementById(id)) { brokenLinks.push(href); }
      } else if (href.slice(0, 5).toLowerCase() !== "data:") {
        brokenLinks.push(href.slice(0, 200));
      }
    });
    var external = [];
    var sel = "script[src], link[href], iframe[src], embed[src], object[data], " +
              "source[src], video[src], audio[src], track[src], input[src]";
    Array.prototype.slice.call(document.querySelectorAll(sel)).forEach(function (el) {
      var u = el.getAttribute("src") || el.getAttribute("href") || el.getAttribute("data") || "";
      if (u.slice(0, 5).toLowerCase() !== "data:") { external.push(el.tagName.toLowerCase() + ":" + u.slice(0, 200)); }
    });
    if (window.performance && performance.getEntriesByType) {
      performance.getEntriesByType("resource").forEach(function (e) {
        if (e.name.slice(0, 5).toLowerCase() !== "data:") { external.push("fetch:" + e.name.slice(0, 200)); }
      });
    }
    var out = document.createElement("pre");
    out.id = "%(id)s";
    out.textContent = JSON.stringify({
      images_total: imgs.length, images_loaded: loaded, broken_images: brokenImages,
      links_total: links.length, broken_links: brokenLinks, external_resources: external
    });
    (document.body || document.documentElement).appendChild(out);
  }
  if (document.readyState === "complete") { run(); }
  else { window.addEventListener("load", run); }
})();
</script>
""".replace("%(id)s", CHECK_ID)

_RESULT_RE = re.compile(r'<pre id="' + CHECK_ID + r'">(.*?)</pre>', re.S)


class BrowserError(RuntimeError):
    """Chromium is missing, failed, timed out or produced no result."""


@dataclass(frozen=True)
class CheckResult:
    """What the browser saw in a report.

    Attributes:
        images_total: ``<img>`` elements in the page.
        images_loaded: those that decoded (complete, natural width > 0).
        broken_images: src prefixes (80 characters) of images that did not decode
            or that are not embedded ``data:`` URIs.
        links_total: ``<a href>`` elements.
        broken_links: hrefs that are ``#id`` without a matching element, or that
            leave the file (anything but ``#...`` and ``data:``).
        external_resources: scripts, style sheets, frames, media ... referenced by
            URL, and every resource the page fetched (should be empty).
    """

    images_total: int
    images_loaded: int
    broken_images: list[str] = field(default_factory=list)
    links_total: int = 0
    broken_links: list[str] = field(default_factory=list)
    external_resources: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Every image loaded from the file itself, every link resolves inside it,
        and nothing outside the file was referenced."""
        return (self.images_loaded == self.images_total and not self.broken_images
                and not self.broken_links and not self.external_resources)


def find_chromium() -> str | None:
    """Path of the first of :data:`CHROMIUM_NAMES` found on ``PATH``, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _require_chromium() -> str:
    exe = find_chromium()
    if exe is None:
        raise BrowserError("no Chromium found on PATH (looked for "
                           + ", ".join(CHROMIUM_NAMES) + "); e.g. apt-get install chromium")
    return exe


def _run_chromium(args: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run headless Chromium with a fresh profile; return the finished process."""
    exe = _require_chromium()
    with tempfile.TemporaryDirectory(prefix="ahs-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu",
               "--disable-dev-shm-usage",  # /dev/shm is small in containers
               f"--user-data-dir={profile}", "--no-first-run", "--no-default-browser-check",
               "--disable-extensions", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--mute-audio",
               "--hide-scrollbars",
               # WebGL on the CPU (SwiftShader): the reports' 3D views draw in screenshots and PDFs
               "--use-angle=swiftshader", "--enable-unsafe-swiftshader", *args]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                                  env={**os.environ, "HOME": profile})
        except subprocess.TimeoutExpired:
            raise BrowserError(f"Chromium did not finish within {timeout_s:g} s: "
                               + " ".join(cmd[-2:])) from None
    if proc.returncode != 0:
        raise BrowserError(f"Chromium exited with status {proc.returncode}: "
                           f"{_tail(proc.stderr)}")
    return proc


def _tail(text: str, n: int = 1500) -> str:
    """The end of Chromium's (very chatty) stderr, for error messages."""
    text = (text or "").strip()
    return text[-n:] if text else "(no output)"


def _html_file(path: str | Path) -> Path:
    p = Path(path).resolve()
    if not p.is_file():
        raise FileNotFoundError(f"no such html file: {p}")
    return p


def check_html(path: str | Path, timeout_s: float = 60) -> CheckResult:
    """Load the html file in headless Chromium and check that it is self-contained.

    Args:
        path: the report (UTF-8 html).
        timeout_s: limit for the Chromium run, seconds.
    Returns:
        a :class:`CheckResult` (``.ok`` says whether all is well).
    Raises:
        FileNotFoundError: no such file.
        BrowserError: no Chromium, or it failed / timed out / printed no result.
    """
    src = _html_file(path)
    text = src.read_text(encoding="utf-8", errors="replace")
    # Before the last </body> when there is one; browsers accept a script after
    # </html> as well, so a fragment without </body> still gets checked.
    idx = text.lower().rfind("</body>")
    checked = text[:idx] + _CHECKER_JS + text[idx:] if idx >= 0 else text + _CHECKER_JS
    with tempfile.TemporaryDirectory(prefix="ahs-check-") as tmp:
        copy = Path(tmp) / src.name
        copy.write_text(checked, encoding="utf-8")
        proc = _run_chromium(["--virtual-time-budget=10000", "--dump-dom", copy.as_uri()],
                             timeout_s)
    m = _RESULT_RE.search(proc.stdout)
    if m is None:
        raise BrowserError(f"the checker script left no result in the page {src} "
                           f"(did it load?): {_tail(proc.stderr)}")
    data = json.loads(html_lib.unescape(m.group(1)))
    return CheckResult(
        images_total=int(data["images_total"]),
        images_loaded=int(data["images_loaded"]),
        broken_images=[str(s) for s in data["broken_images"]],
        links_total=int(data["links_total"]),
        broken_links=[str(s) for s in data["broken_links"]],
        external_resources=[str(s) for s in data["external_resources"]],
    )


def screenshot(path: str | Path, png_out: str | Path, width: int = 1200, height: int = 2000,
               timeout_s: float = 60) -> Path:
    """Render the top ``width`` x ``height`` CSS pixels of the page to a PNG.

    The PNG is written atomically (Chromium writes a temporary sibling that is then
    renamed onto ``png_out``).  Returns ``png_out``.
    """
    src = _html_file(path)
    out = Path(png_out)
    with atomic_path(out) as tmp:
        _run_chromium([f"--window-size={int(width)},{int(height)}",
                       "--virtual-time-budget=10000", f"--screenshot={tmp}", src.as_uri()],
                      timeout_s)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise BrowserError(f"Chromium wrote no screenshot of {src}")
        set_default_mode(tmp)
    return out


def print_pdf(path: str | Path, pdf_out: str | Path, timeout_s: float = 60) -> Path:
    """Print the page to PDF (Chromium's print layout: the report's print CSS, no
    browser header/footer), written atomically; returns ``pdf_out``."""
    src = _html_file(path)
    out = Path(pdf_out)
    with atomic_path(out) as tmp:
        _run_chromium(["--virtual-time-budget=10000", "--no-pdf-header-footer",
                       f"--print-to-pdf={tmp}", src.as_uri()], timeout_s)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise BrowserError(f"Chromium wrote no PDF of {src}")
        set_default_mode(tmp)
    return out
