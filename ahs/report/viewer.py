"""An interactive 3D view of a triangle mesh inside the one HTML file of a report.

The mesh travels in the page (base64 arrays: float32 positions, uint8 sRGB vertex
colours, uint32 triangles) and is drawn by a small WebGL program written here, so the
report stays one file that needs no network and no viewer library (three.js would add
about 700 kB to every report for one mesh and a turntable).  Drag turns the hand,
the wheel (or a pinch) zooms, a double click resets the view.  Without WebGL (or in a
printout) the figure's still image, rendered beside it, stands in.

:func:`mesh_view_data` packs a mesh; :data:`VIEWER_JS` is the program, included once
per page by :mod:`ahs.report.html`.
"""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["VIEWER_JS", "colour_bar_css", "mesh_view_data", "sd_colours"]


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def mesh_view_data(vertices: npt.ArrayLike, faces: npt.ArrayLike, colours: npt.ArrayLike | None = None
                   ) -> dict[str, Any]:
    """The page's data for one mesh.

    Args:
        vertices: (V, 3) positions (any unit: the view centres and scales them).
        faces: (F, 3) vertex indices.
        colours: (V, 3) uint8 sRGB vertex colours, or None for one neutral colour.
    Returns:
        A JSON-ready dict (``n``, ``positions``, ``colours``, ``indices``: base64).
    Raises:
        ValueError: shapes that do not match, or an index out of range.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(V) == 0 or len(F) == 0:
        raise ValueError(f"expected (V, 3) vertices and (F, 3) faces, got {V.shape} and {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise ValueError("a face index is out of range")
    c = V.mean(axis=0)
    r = float(np.max(np.linalg.norm(V - c, axis=1))) or 1.0
    P = ((V - c) / r).astype("<f4")
    if colours is None:
        C = np.tile(np.array([[200, 170, 150]], np.uint8), (len(V), 1))
    else:
        C = np.asarray(colours)
        if C.shape != (len(V), 3) or C.dtype != np.uint8:
            raise ValueError(f"colours must be ({len(V)}, 3) uint8, got {C.shape} {C.dtype}")
    return {"n": int(len(V)), "positions": _b64(P), "colours": _b64(C),
            "indices": _b64(F.astype("<u4"))}


def sd_colours(values: npt.ArrayLike, top: float | None = None, cmap: str = "viridis"
               ) -> tuple[np.ndarray, float]:
    """(V, 3) uint8 sRGB colours of ``values`` on a matplotlib colormap from 0 to ``top``
    (default: the 99th percentile), and that ``top``
    (:func:`ahs.report.figures.sequential_colours` on that scale, as bytes)."""
    from ahs.report.figures import sequential_colours

    v = np.asarray(values, dtype=np.float64)
    top = float(np.percentile(v, 99)) if top is None else float(top)
    top = max(top, 1e-12)
    rgb, _, _ = sequential_colours(v, cmap, limits=(0.0, top))
    return np.round(255 * rgb).astype(np.uint8), top


def colour_bar_css(cmap: str = "viridis", stops: int = 9) -> str:
    """A CSS ``linear-gradient`` of ``cmap`` (for the legend beside a view)."""
    import matplotlib

    m = matplotlib.colormaps[cmap]
    parts = []
    for k in range(stops):
        t = k / (stops - 1)
        r, g, b, _ = m(t)
        parts.append(f"rgb({round(255 * r)},{round(255 * g)},{round(255 * b)}) {100 * t:.0f}%")
    return "linear-gradient(to right, " + ", ".join(parts) + ")"


def view_script(canvas_id: str, data: dict[str, Any]) -> str:
    """The call that draws ``data`` into the canvas ``canvas_id``."""
    return f"<script>ahsMeshView({json.dumps(canvas_id)}, {json.dumps(data)});</script>"


#: The viewer: WebGL 1 (with 32-bit indices) or 2, per-vertex colour, a head light and
#: a little ambient light; turntable rotation about the view's vertical axis and
#: tilt about its horizontal one.
VIEWER_JS = r"""
function ahsMeshView(id, d) {
  var canvas = document.getElementById(id);
  if (!canvas) return;
  var gl = canvas.getContext("webgl", {antialias: true, preserveDrawingBuffer: true});
  if (!gl || !gl.getExtension("OES_element_index_uint")) return;  // the still image stays
  function bytes(s) { var b = atob(s), a = new Uint8Array(b.length);
    for (var i = 0; i < b.length; i++) a[i] = b.charCodeAt(i); return a.buffer; }
  var P = new Float32Array(bytes(d.positions)), C = new Uint8Array(bytes(d.colours));
  var I = new Uint32Array(bytes(d.indices)), n = d.n, N = new Float32Array(3 * n);
  for (var t = 0; t < I.length; t += 3) {  // area-weighted vertex normals
    var a = 3 * I[t], b = 3 * I[t + 1], c = 3 * I[t + 2];
    var ux = P[b] - P[a], uy = P[b + 1] - P[a + 1], uz = P[b + 2] - P[a + 2];
    var vx = P[c] - P[a], vy = P[c + 1] - P[a + 1], vz = P[c + 2] - P[a + 2];
    var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    [a, b, c].forEach(function (k) { N[k] += nx; N[k + 1] += ny; N[k + 2] += nz; });
  }
  function shader(type, src) { var s = gl.createShader(type); gl.shaderSource(s, src);
    gl.compileShader(s); return s; }
  var prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER,
    "attribute vec3 p; attribute vec3 nrm; attribute vec3 col; uniform mat3 R; uniform float s;" +
    "uniform float aspect; varying vec3 vc; varying vec3 vn;" +
    "void main() { vec3 q = R * p; gl_Position = vec4(s * q.x / aspect, s * q.y, -0.5 * q.z, 1.0);" +
    " vn = R * nrm; vc = col; }"));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
    "precision mediump float; varying vec3 vc; varying vec3 vn;" +
    "void main() { vec3 c = pow(vc, vec3(2.2)); float l = abs(normalize(vn).z);" +
    " gl_FragColor = vec4(pow(c * (0.25 + 0.75 * l), vec3(1.0 / 2.2)), 1.0); }"));
  gl.linkProgram(prog); gl.useProgram(prog);
  function attr(name, arr, size, type, norm) { var buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf); gl.bufferData(gl.ARRAY_BUFFER, arr, gl.STATIC_DRAW);
    var loc = gl.getAttribLocation(prog, name); gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, type, norm, 0, 0); }
  attr("p", P, 3, gl.FLOAT, false); attr("nrm", N, 3, gl.FLOAT, false);
  attr("col", C, 3, gl.UNSIGNED_BYTE, true);
  var ib = gl.createBuffer(); gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
  gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, I, gl.STATIC_DRAW);
  var yaw = 0.0, pitch = 0.0, zoom = 0.9, drag = null;
  function draw() {
    var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    // R = Rx(pitch) Ry(yaw), column-major for WebGL
    var R = [cy, sp * sy, -cp * sy, 0, cp, sp, sy, -sp * cy, cp * cy];
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(1, 1, 1, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.uniformMatrix3fv(gl.getUniformLocation(prog, "R"), false, new Float32Array(R));
    gl.uniform1f(gl.getUniformLocation(prog, "s"), zoom);
    gl.uniform1f(gl.getUniformLocation(prog, "aspect"), canvas.width / canvas.height);
    gl.drawElements(gl.TRIANGLES, I.length, gl.UNSIGNED_INT, 0);
  }
  canvas.addEventListener("pointerdown", function (e) { drag = [e.clientX, e.clientY];
    canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", function (e) { if (!drag) return;
    yaw += 0.01 * (e.clientX - drag[0]); pitch += 0.01 * (e.clientY - drag[1]);
    pitch = Math.max(-1.55, Math.min(1.55, pitch)); drag = [e.clientX, e.clientY]; draw(); });
  canvas.addEventListener("pointerup", function () { drag = null; });
  canvas.addEventListener("wheel", function (e) { e.preventDefault();
    zoom = Math.max(0.3, Math.min(5.0, zoom * Math.exp(-0.001 * e.deltaY))); draw(); }, {passive: false});
  canvas.addEventListener("dblclick", function () { yaw = 0; pitch = 0; zoom = 0.9; draw(); });
  canvas.parentNode.classList.add("live");  // the canvas is drawn: hide the still image
  draw();
}
"""
