"""A small, dependency-free builder for self-contained HTML reports.

A :class:`Report` is a tree of :class:`Section` objects holding paragraphs, tables,
figures and collapsible preformatted blocks.  :meth:`Report.write` renders it to ONE
html file:

* every figure is embedded as a ``data:image/png;base64,...`` URI, so the file can be
  mailed, archived or opened offline and still shows everything;
* the only styling is an inline ``<style>`` using system fonts, and there is no
  JavaScript and no reference to any external resource (no CDN, web font or http
  link) -- a report must look the same in ten years and leak nothing when opened;
* a table of contents with ``#anchor`` links heads the page; rendering checks that
  every ``href="#..."`` names an ``id`` in the page, so the contents cannot dangle;
* figures and tables are numbered in document order ("Figure 3.", "Table 2."), and
  sections hierarchically ("2.1"), at render time, so sections built out of order
  still number correctly;
* the file is written atomically (temporary sibling, then ``os.replace``), so a
  reader never sees half a report.

All text given to the builder is plain text and is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import json
import math
import numbers
import os
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ahs.io.atomic import atomic_path

__all__ = ["Report", "Section", "set_default_mode"]

#: The eight bytes every PNG file starts with (PNG spec, section 5.2).
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: ids the builder uses itself.
_RESERVED_IDS = frozenset({"contents", "top"})
#: What an explicit anchor may look like: safe in an attribute and in a URL fragment
#: without escaping (HTML allows more, but report anchors need not).
_ANCHOR_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_\-.:]*$")
#: Deepest section level (h2 for top-level sections ... h6).
_MAX_DEPTH = 5

_CSS = """
:root { color-scheme: light; }
html { -webkit-text-size-adjust: 100%; }
body {
  font-family: system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial,
               "Noto Sans", "Liberation Sans", sans-serif;
  font-size: 16px; line-height: 1.55; color: #1d1f21; background: #ffffff;
  max-width: 1100px; margin: 0 auto; padding: 1.5rem 1.25rem 4rem;
}
header { border-bottom: 2px solid #1d1f21; margin-bottom: 1.2rem; }
h1 { font-size: 1.9rem; line-height: 1.2; margin: 0.3rem 0 0.3rem; }
.subtitle { color: #4a4f55; margin: 0 0 0.8rem; }
h2 { font-size: 1.45rem; margin: 2.2rem 0 0.6rem; padding-bottom: 0.2rem;
     border-bottom: 1px solid #d0d4d9; }
h3 { font-size: 1.2rem; margin: 1.7rem 0 0.5rem; }
h4, h5, h6 { font-size: 1.05rem; margin: 1.4rem 0 0.4rem; }
.secnum { color: #5f666d; margin-right: 0.45em; font-variant-numeric: tabular-nums; }
p { margin: 0.6rem 0; max-width: 48em; }
nav#contents { background: #f5f6f8; border: 1px solid #dfe2e6; border-radius: 6px;
               padding: 0.5rem 1.2rem 0.7rem; margin: 1rem 0 1.5rem; }
nav#contents h2 { font-size: 1.1rem; border: 0; margin: 0.4rem 0 0.3rem; padding: 0; }
nav ol { list-style: none; margin: 0.1rem 0; padding-left: 1.3em; }
nav > ol { padding-left: 0; }
nav li { margin: 0.1rem 0; }
a { color: #0b5cad; text-decoration: none; }
a:hover { text-decoration: underline; }
.table-wrap { overflow-x: auto; margin: 1.3rem 0; }
table { border-collapse: collapse; margin: 0 auto; font-size: 0.92rem; }
caption { caption-side: top; text-align: left; padding: 0 0 0.4rem; color: #2b2f33; }
th, td { border: 1px solid #c9ced4; padding: 0.28rem 0.65rem; vertical-align: top; }
thead th { background: #eef0f3; font-weight: 600; text-align: left; }
tbody tr:nth-child(even) { background: #fafbfc; }
th.num { text-align: right; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.na { color: #8a9096; }
figure { margin: 1.6rem auto; text-align: center; }
figure img { max-width: 100%; height: auto; display: block; margin: 0 auto; }
figcaption { max-width: 52em; margin: 0.55rem auto 0; text-align: left;
             font-size: 0.93rem; color: #2b2f33; }
.label { font-weight: 600; }
details { margin: 1rem 0; border: 1px solid #dfe2e6; border-radius: 6px;
          padding: 0.4rem 0.8rem; background: #fbfbfc; }
summary { cursor: pointer; font-weight: 600; }
pre { overflow-x: auto; margin: 0.5rem 0 0.2rem; padding: 0.6rem 0.8rem;
      background: #f3f5f7; border-radius: 4px; font-size: 0.84rem; line-height: 1.4;
      font-family: ui-monospace, SFMono-Regular, Menlo, Consolas, "Liberation Mono",
                   monospace; }
.mesh-view canvas { display: none; width: 100%; max-width: 640px; aspect-ratio: 4 / 3;
                    margin: 0 auto; border: 1px solid #dfe2e6; border-radius: 4px;
                    cursor: grab; touch-action: none; }
.mesh-view .live canvas { display: block; }
.mesh-view .live .no-webgl { display: none; }
.mesh-view .legend { font-size: 0.85rem; color: #2b2f33; margin: 0.4rem auto 0; }
.mesh-view .legend .bar { display: inline-block; width: 12em; height: 0.8em;
                          vertical-align: middle; margin: 0 0.5em; border: 1px solid #c9ced4; }
@media print {
  body { max-width: none; padding: 0; font-size: 11pt; }
  nav#contents { break-after: page; }
  figure, .table-wrap, details { break-inside: avoid; }
  a { color: inherit; }
}
""".strip()


def _esc(text: Any) -> str:
    """HTML-escape ``text`` for element content and double-quoted attributes."""
    return html.escape(str(text), quote=True)


def _require_text(value: Any, what: str) -> str:
    """``value`` as a stripped non-empty string, else ValueError naming ``what``."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value.strip()


def _slug(title: str) -> str:
    """An anchor made from a title: lower-case ASCII words joined by '-'."""
    s = re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")
    if not s or not s[0].isalpha():
        s = "s-" + s if s else "section"
    return s


def _png_size(data: bytes) -> tuple[int, int]:
    """(width, height) in pixels from a PNG's IHDR chunk.

    Raises:
        ValueError: ``data`` is not a PNG.
    """
    # Signature (8 bytes), chunk length (4), "IHDR" (4), width (4), height (4).
    if len(data) < 24 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ValueError("figure data is not a PNG image (bad signature or header)")
    width, height = struct.unpack(">II", data[16:24])
    if width == 0 or height == 0:
        raise ValueError("figure PNG has zero width or height")
    return int(width), int(height)


def _is_number(v: Any) -> bool:
    """True for ints and reals (Python and NumPy), False for bools and the rest."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _check_format(spec: str, where: str) -> str:
    """Fail early (at ``table()``, not at render) on a bad float format spec."""
    if not isinstance(spec, str):
        raise ValueError(f"{where}: format must be a str format spec like '.3g', got {spec!r}")
    try:
        format(1.5, spec)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: invalid float format spec {spec!r}: {exc}") from None
    return spec


# ---------------------------------------------------------------------------------
# Blocks


@dataclass(frozen=True)
class _Paragraph:
    text: str


@dataclass(frozen=True)
class _Details:
    summary: str
    text: str
    open: bool


@dataclass(frozen=True)
class _Table:
    anchor: str
    header: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    caption: str
    formats: tuple[str, ...]  # one float format spec per column
    numeric: tuple[bool, ...]  # column holds only numbers (right-aligned header)


@dataclass(frozen=True)
class _MeshView:
    anchor: str
    data: dict  # ahs.report.viewer.mesh_view_data
    caption: str
    alt: str
    legend: tuple[str, str, str] | None  # (CSS gradient, low label, high label)


@dataclass(frozen=True)
class _Figure:
    anchor: str
    data: bytes  # PNG file bytes
    caption: str
    alt: str
    width: int  # px, from the PNG header
    height: int


class _Counters:
    """Document-order numbers, filled in while rendering."""

    def __init__(self) -> None:
        self.figure = 0
        self.table = 0


class Section:
    """A titled part of a :class:`Report`; create with :meth:`Report.section` or
    :meth:`Section.section` (nesting), then add content in reading order."""

    def __init__(self, report: Report, title: str, anchor: str, depth: int) -> None:
        self._report = report
        self.title = title
        self.anchor = anchor
        self.depth = depth  # 1 for top-level sections
        self._blocks: list[Any] = []

    def section(self, title: str, anchor: str | None = None) -> Section:
        """Add a subsection after the content added so far and return it.

        Raises:
            ValueError: empty title, bad/duplicate anchor, or nesting deeper than
                five levels (h6).
        """
        if self.depth >= _MAX_DEPTH:
            raise ValueError(f"sections nest at most {_MAX_DEPTH} levels deep")
        sub = self._report._new_section(title, anchor, self.depth + 1)
        self._blocks.append(sub)
        return sub

    def paragraph(self, text: str) -> None:
        """Add plain text (HTML-escaped).  A blank line starts a new paragraph and a
        single newline becomes a line break, so pre-wrapped prose keeps its shape."""
        if not isinstance(text, str):
            raise ValueError(f"paragraph text must be a str, got {type(text).__name__}")
        self._blocks.append(_Paragraph(text))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str,
              formats: Mapping[int | str, str] | Sequence[str | None] | None = None,
              float_format: str = ".4g", anchor: str | None = None) -> str:
        """Add a numbered table; return its anchor id.

        Args:
            header: column titles, plain text.
            rows: one sequence per row, as long as ``header``.  Cells: None (shown
                empty), numbers (ints as is, floats through the column's format; NaN
                shows as an em dash, infinities as inf / -inf), anything else via
                ``str``.  Numeric cells are right-aligned, and so is the header of a
                column that holds only numbers.
            caption: required, non-empty plain text, shown above the table after
                "Table N.".
            formats: per-column float format specs (``format(x, spec)``, e.g.
                ".2f"): a mapping from column index or header text to spec, or a
                sequence with one spec (or None for the default) per column.
            float_format: the spec for columns without their own.
            anchor: the table's id (default: generated).
        Raises:
            ValueError: empty caption, ragged rows, a bad format spec or anchor.
        """
        caption = _require_text(caption, "table caption")
        # Header cells may be empty (a row-label column), but are text.
        head = tuple(str(h) for h in header)
        if not head:
            raise ValueError("a table needs at least one column")
        body = []
        for k, row in enumerate(rows):
            row = tuple(row)
            if len(row) != len(head):
                raise ValueError(f"table row {k} has {len(row)} cells, the header {len(head)}")
            body.append(row)
        default = _check_format(float_format, "table float_format")
        specs = [default] * len(head)
        if formats is not None:
            if isinstance(formats, Mapping):
                for key, spec in formats.items():
                    if isinstance(key, str):
                        if key not in head:
                            raise ValueError(f"table formats: no column titled {key!r}")
                        col = head.index(key)
                    elif isinstance(key, int) and -len(head) <= key < len(head):
                        col = key % len(head)
                    else:
                        raise ValueError(f"table formats: bad column key {key!r}")
                    specs[col] = _check_format(spec, f"table column {head[col]!r}")
            else:
                formats = list(formats)
                if len(formats) != len(head):
                    raise ValueError(f"table formats has {len(formats)} entries, "
                                     f"the header {len(head)}")
                for col, spec in enumerate(formats):
                    if spec is not None:
                        specs[col] = _check_format(spec, f"table column {head[col]!r}")
        numeric = tuple(
            any(r[c] is not None for r in body)
            and all(r[c] is None or _is_number(r[c]) for r in body)
            for c in range(len(head)))
        anchor = self._report._claim(anchor, "tab")
        self._blocks.append(_Table(anchor, head, tuple(body), caption, tuple(specs), numeric))
        return anchor

    def figure(self, png: bytes | str | os.PathLike[str], caption: str, alt: str,
               anchor: str | None = None) -> str:
        """Add a numbered figure embedded as a base64 data URI; return its anchor id.

        Args:
            png: PNG file bytes, or the path of a PNG file (read now).
            caption: required, non-empty plain text, shown below the image after
                "Figure N.".
            alt: required, non-empty text alternative for the image (screen
                readers, and what shows if the image cannot be decoded).
            anchor: the figure's id (default: generated).
        Raises:
            ValueError: empty caption or alt, data that is not a PNG.
            FileNotFoundError: a path that does not exist.
        """
        caption = _require_text(caption, "figure caption")
        alt = _require_text(alt, "figure alt text")
        if isinstance(png, (bytes, bytearray, memoryview)):
            data = bytes(png)
        elif isinstance(png, (str, os.PathLike)):
            data = Path(png).read_bytes()
        else:
            raise ValueError(f"figure needs PNG bytes or a path, got {type(png).__name__}")
        width, height = _png_size(data)
        anchor = self._report._claim(anchor, "fig")
        self._blocks.append(_Figure(anchor, data, caption, alt, width, height))
        return anchor

    def mesh_view(self, data: dict[str, Any], caption: str, alt: str,
                  legend: tuple[str, str, str] | None = None, anchor: str | None = None) -> str:
        """Add a numbered figure that is an interactive 3D view of a mesh (WebGL, in the
        page: :mod:`ahs.report.viewer`); return its anchor id.

        Args:
            data: :func:`ahs.report.viewer.mesh_view_data` of the mesh.
            caption: required plain text ("drag to turn ..." is added).
            alt: required text alternative (the canvas's label).
            legend: (CSS gradient, label at its left, label at its right), or None.
        """
        caption = _require_text(caption, "figure caption")
        alt = _require_text(alt, "figure alt text")
        if not isinstance(data, dict) or not {"n", "positions", "colours", "indices"} <= set(data):
            raise ValueError("mesh_view needs ahs.report.viewer.mesh_view_data(...)")
        anchor = self._report._claim(anchor, "fig")
        self._blocks.append(_MeshView(anchor, data, caption, alt, legend))
        self._report._has_mesh_view = True
        return anchor

    def details(self, summary: str, preformatted_text: Any, open: bool = False) -> None:
        """Add a collapsible block of preformatted text (configs, versions).

        Args:
            summary: the always-visible one-line label.
            preformatted_text: a str shown verbatim, or any JSON-serialisable object
                (dict, list), shown as indented JSON with sorted keys.
            open: start expanded (e.g. for printing: print shows closed blocks
                closed).
        """
        summary = _require_text(summary, "details summary")
        if isinstance(preformatted_text, str):
            text = preformatted_text
        else:
            text = json.dumps(preformatted_text, indent=2, sort_keys=True, default=str)
        self._blocks.append(_Details(summary, text, bool(open)))

    # -- rendering --------------------------------------------------------------

    def _number_label(self, numbers_: tuple[int, ...]) -> str:
        return ".".join(str(n) for n in numbers_)

    def _render(self, out: list[str], number: tuple[int, ...], counters: _Counters) -> None:
        h = f"h{self.depth + 1}"
        out.append(f'<section id="{self.anchor}">')
        out.append(f'<{h}><span class="secnum">{self._number_label(number)}</span>'
                   f"{_esc(self.title)}</{h}>")
        sub = 0
        for block in self._blocks:
            if isinstance(block, Section):
                sub += 1
                block._render(out, number + (sub,), counters)
            elif isinstance(block, _Paragraph):
                for p in re.split(r"\n\s*\n", block.text.strip()):
                    if p.strip():
                        out.append("<p>" + "<br>".join(_esc(line) for line in p.split("\n"))
                                   + "</p>")
            elif isinstance(block, _Table):
                counters.table += 1
                out.append(_render_table(block, counters.table))
            elif isinstance(block, _Figure):
                counters.figure += 1
                out.append(_render_figure(block, counters.figure))
            elif isinstance(block, _MeshView):
                counters.figure += 1
                out.append(_render_mesh_view(block, counters.figure))
            elif isinstance(block, _Details):
                attr = " open" if block.open else ""
                out.append(f"<details{attr}><summary>{_esc(block.summary)}</summary>"
                           f"<pre>{_esc(block.text)}</pre></details>")
            else:  # pragma: no cover - every block type is handled above
                raise TypeError(f"unknown block {block!r}")
        out.append("</section>")

    def _toc(self, out: list[str], number: tuple[int, ...]) -> None:
        out.append(f'<li><a href="#{self.anchor}"><span class="secnum">'
                   f"{self._number_label(number)}</span>{_esc(self.title)}</a>")
        subs = [b for b in self._blocks if isinstance(b, Section)]
        if subs:
            out.append("<ol>")
            for k, s in enumerate(subs, 1):
                s._toc(out, number + (k,))
            out.append("</ol>")
        out.append("</li>")


def _format_cell(v: Any, spec: str) -> tuple[str, str]:
    """(escaped text, css classes) of one table cell."""
    if v is None:
        return "", ""
    if _is_number(v):
        if isinstance(v, numbers.Integral):
            return _esc(str(int(v))), "num"
        x = float(v)
        if math.isnan(x):
            return "\u2014", "num na"
        if math.isinf(x):
            return ("inf" if x > 0 else "-inf"), "num"
        return _esc(format(x, spec)), "num"
    return _esc(v), ""


def _render_table(t: _Table, number: int) -> str:
    parts = [f'<div class="table-wrap"><table id="{t.anchor}">',
             f'<caption><span class="label">Table {number}.</span> {_esc(t.caption)}</caption>',
             "<thead><tr>"]
    for h, num in zip(t.header, t.numeric):
        cls = ' class="num"' if num else ""
        parts.append(f'<th scope="col"{cls}>{_esc(h)}</th>')
    parts.append("</tr></thead><tbody>")
    for row in t.rows:
        parts.append("<tr>")
        for v, spec in zip(row, t.formats):
            text, cls = _format_cell(v, spec)
            parts.append(f'<td class="{cls}">{text}</td>' if cls else f"<td>{text}</td>")
        parts.append("</tr>")
    parts.append("</tbody></table></div>")
    return "".join(parts)


def _render_figure(f: _Figure, number: int) -> str:
    b64 = base64.b64encode(f.data).decode("ascii")
    return (f'<figure id="{f.anchor}">'
            f'<img src="data:image/png;base64,{b64}" alt="{_esc(f.alt)}" '
            f'width="{f.width}" height="{f.height}">'
            f'<figcaption><span class="label">Figure {number}.</span> {_esc(f.caption)}'
            f"</figcaption></figure>")


def _render_mesh_view(m: _MeshView, number: int) -> str:
    from ahs.report.viewer import view_script

    canvas = f"{m.anchor}-canvas"
    legend = ""
    if m.legend is not None:
        grad, lo, hi = m.legend
        legend = (f'<div class="legend">{_esc(lo)}<span class="bar" style="background: {_esc(grad)}"></span>'
                  f"{_esc(hi)}</div>")
    return (f'<figure id="{m.anchor}" class="mesh-view"><div class="stage">'
            f'<canvas id="{canvas}" width="960" height="720" role="img" aria-label="{_esc(m.alt)}"></canvas>'
            f'<p class="no-webgl">(An interactive 3D view: it needs JavaScript and WebGL.)</p></div>{legend}'
            f'<figcaption><span class="label">Figure {number}.</span> {_esc(m.caption)} '
            f"Drag to turn, the wheel to zoom, double click to reset.</figcaption></figure>"
            + view_script(canvas, m.data))


class Report:
    """A self-contained HTML report: a title, a table of contents and sections.

    Example::

        rep = Report("Fit of subject 3")
        s = rep.section("Depth residuals")
        s.paragraph("Rendered minus observed depth, frame 12.")
        s.figure(png_bytes, caption="Residual map of frame 12.", alt="residual map")
        rep.write("outputs/report.html")
    """

    def __init__(self, title: str, subtitle: str | None = None) -> None:
        self.title = _require_text(title, "report title")
        self.subtitle = None if subtitle is None else _require_text(subtitle, "report subtitle")
        self._has_mesh_view = False
        self._sections: list[Section] = []
        self._ids: set[str] = set(_RESERVED_IDS)
        self._auto = {"fig": 0, "tab": 0}

    # -- building ---------------------------------------------------------------

    def section(self, title: str, anchor: str | None = None) -> Section:
        """Add a top-level section (after those added so far) and return it.

        Args:
            title: plain-text heading.
            anchor: its id for ``#anchor`` links (default: made from the title,
                made unique with a numeric suffix).
        Raises:
            ValueError: empty title, an anchor that is malformed or already used.
        """
        sec = self._new_section(title, anchor, 1)
        self._sections.append(sec)
        return sec

    def _new_section(self, title: str, anchor: str | None, depth: int) -> Section:
        title = _require_text(title, "section title")
        if anchor is None:
            base = _slug(title)
            anchor, k = base, 2
            while anchor in self._ids:
                anchor, k = f"{base}-{k}", k + 1
            self._ids.add(anchor)
        else:
            anchor = self._claim(anchor, None)
        return Section(self, title, anchor, depth)

    def _claim(self, anchor: str | None, prefix: str | None) -> str:
        """Reserve an explicit anchor (validated, unique) or generate one."""
        if anchor is None:
            assert prefix is not None
            while True:
                self._auto[prefix] += 1
                anchor = f"{prefix}-{self._auto[prefix]}"
                if anchor not in self._ids:
                    break
        elif not isinstance(anchor, str) or not _ANCHOR_RE.match(anchor):
            raise ValueError(f"anchor {anchor!r} must start with a letter and contain "
                             "only letters, digits, '-', '_', '.' or ':'")
        elif anchor in self._ids:
            raise ValueError(f"anchor {anchor!r} is already used in this report")
        self._ids.add(anchor)
        return anchor

    # -- output -----------------------------------------------------------------

    def render(self) -> str:
        """The whole report as one HTML5 document (str).

        Raises:
            RuntimeError: an internal ``#anchor`` link without a matching id (a bug
                in this module, checked so that it can never ship).
        """
        out: list[str] = [
            "<!DOCTYPE html>",
            '<html lang="en">',
            "<head>",
            '<meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            '<meta name="generator" content="ahs.report">',
            f"<title>{_esc(self.title)}</title>",
            f"<style>\n{_CSS}\n</style>",
        ]
        if self._has_mesh_view:
            from ahs.report.viewer import VIEWER_JS

            out.append(f"<script>{VIEWER_JS}</script>")
        out += [
            "</head>",
            '<body id="top">',
            f"<header><h1>{_esc(self.title)}</h1>",
        ]
        if self.subtitle:
            out.append(f'<p class="subtitle">{_esc(self.subtitle)}</p>')
        out.append("</header>")
        if self._sections:
            out.append('<nav id="contents" aria-label="Contents"><h2>Contents</h2><ol>')
            for k, s in enumerate(self._sections, 1):
                s._toc(out, (k,))
            out.append("</ol></nav>")
        out.append("<main>")
        counters = _Counters()
        for k, s in enumerate(self._sections, 1):
            s._render(out, (k,), counters)
        out.append("</main>")
        out.append("</body>")
        out.append("</html>")
        doc = "\n".join(out) + "\n"
        _check_internal_links(doc)
        return doc

    def write(self, path: str | Path) -> Path:
        """Render and write the report to ``path`` atomically; return the path.

        The document is rendered completely before anything touches the disk, and
        then written to a temporary sibling that is renamed onto ``path``: a failure
        leaves neither a partial report nor a temporary file behind.
        """
        path = Path(path)
        doc = self.render()
        with atomic_path(path) as tmp:
            tmp.write_text(doc, encoding="utf-8")
            set_default_mode(tmp)
        return path


def _umask() -> int:
    """The process umask, read without changing it where Linux allows."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: the classic set-and-restore
    os.umask(mask)
    return mask


def set_default_mode(path: str | Path) -> None:
    """Give ``path`` the mode an ordinary new file gets (0o666 minus the umask).

    The atomic writer's temporary file is created private (0o600, ``mkstemp``); a
    report is meant to be shared or served, so it gets the usual permissions.
    """
    os.chmod(path, 0o666 & ~_umask())


def _check_internal_links(doc: str) -> None:
    """Raise RuntimeError if a ``href="#x"`` has no element with ``id="x"``."""
    ids = set(re.findall(r'\sid="([^"]+)"', doc))
    missing = sorted({h for h in re.findall(r'href="#([^"]*)"', doc)} - ids)
    if missing:
        raise RuntimeError(f"report links to missing anchors: {missing}")
