"""Self-contained HTML evaluation reports (``ahs report``).

Modules:
    html: a dependency-free document builder that writes ONE html file with every
        figure embedded as a ``data:`` URI (no scripts, no external resources).
    figures: matplotlib (Agg) figures returned as PNG bytes, with a perceptual
        diverging colour map made with colour-science.
    mesh_render: a shaded Mitsuba 3 preview of a hand mesh as PNG bytes.
    browser: a headless-Chromium check that a written report really is
        self-contained (every image decodes, every link resolves), plus screenshot
        and PDF export.

The submodules are imported lazily by the caller (``from ahs.report.html import
Report``) so that building a page does not pull in matplotlib or Mitsuba.
"""

from __future__ import annotations
