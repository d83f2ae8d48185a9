"""Mesh previews with Mitsuba: size, framing, background, per-vertex colours, sRGB."""

from __future__ import annotations

import io
import shutil

import colour
import numpy as np
import pytest
from PIL import Image

from ahs.errors import InputError
from ahs.report import mesh_render
from ahs.report.mesh_render import linear_to_srgb, render_mesh_png, srgb_to_linear


def icosphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (N, 3) vertices, (F, 3) faces wound outwards."""
    t = (1.0 + 5.0 ** 0.5) / 2.0
    V = [np.array(v, float) for v in
         [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
          (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]]
    V = [v / np.linalg.norm(v) for v in V]
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = V[a] + V[b]
                V.append(m / np.linalg.norm(m))
                cache[key] = len(V) - 1
            return cache[key]

        new = []
        for a, b, c in F:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        F = new
    return np.array(V), np.array(F, dtype=np.int64)


def _decode(png: bytes) -> np.ndarray:
    im = Image.open(io.BytesIO(png))
    assert im.mode == "RGB"
    return np.asarray(im).astype(int)


@pytest.fixture(scope="module")
def sphere() -> tuple[np.ndarray, np.ndarray]:
    V, F = icosphere(2)
    return V * 0.04 + np.array([0.01, -0.02, 0.55]), F  # a hand-sized ball 0.55 m away


def test_sphere_is_framed_lit_and_on_background(sphere):
    V, F = sphere
    img = _decode(render_mesh_png(V, F, width=64, height=48, spp=4))
    assert img.shape == (48, 64, 3)
    centre = img[24, 32]
    assert not np.array_equal(centre, [255, 255, 255])  # the mesh, not background
    assert centre.sum() > 3 * 60  # and lit, not black
    for y, x in [(0, 0), (0, 63), (47, 0), (47, 63)]:
        assert np.array_equal(img[y, x], [255, 255, 255]), (y, x)
    # Framing: the ball fills most of the image height but stays inside it.
    rows = np.flatnonzero((img != 255).any(axis=(1, 2)))
    assert rows.min() > 0 and rows.max() < 47 and rows.max() - rows.min() > 0.6 * 48


def test_colors_orientation_and_background(sphere):
    V, F = sphere
    n = len(V)
    # A red ball and a small blue one further along +x (image right in the camera frame).
    V2 = np.vstack([V, (V - V.mean(0)) * 0.5 + V.mean(0) + [0.09, 0.0, 0.0]])
    F2 = np.vstack([F, F + n])
    colors = np.vstack([np.tile([0.9, 0.1, 0.1], (n, 1)), np.tile([0.1, 0.2, 0.9], (n, 1))])
    img = _decode(render_mesh_png(V2, F2, width=80, height=48, spp=4, colors=colors,
                                  background=(0.5, 0.5, 0.5)))
    assert img.shape == (48, 80, 3)
    # sRGB 0.5 background survives the linear composite exactly (128 of 255).
    assert np.array_equal(img[0, 0], [128, 128, 128])
    red = (img[..., 0] > img[..., 2] + 60)
    blue = (img[..., 2] > img[..., 0] + 60)
    assert red.sum() > 50 and blue.sum() > 10
    assert np.nonzero(red)[1].mean() < np.nonzero(blue)[1].mean()
    with pytest.raises(InputError):
        render_mesh_png(V2, F2, colors=colors[:-1])
    with pytest.raises(InputError):
        render_mesh_png(V2, F2, colors=colors * 2.0)


def test_srgb_transfer_functions_match_colour_science():
    x = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(linear_to_srgb(x), colour.models.eotf_inverse_sRGB(x), atol=1e-12)
    np.testing.assert_allclose(srgb_to_linear(x), colour.models.eotf_sRGB(x), atol=1e-12)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    assert round(float(linear_to_srgb(0.5)) * 255) == 188  # encoded, not linear (128)


def test_bad_meshes_are_rejected(sphere):
    V, F = sphere
    with pytest.raises(InputError):
        render_mesh_png(V, F + len(V))  # indices out of range
    with pytest.raises(InputError):
        render_mesh_png(V[:, :2], F)
    with pytest.raises(InputError):
        render_mesh_png(np.zeros((3, 3)), np.array([[0, 1, 2]]))  # no extent
    with pytest.raises(InputError):
        render_mesh_png(V, F, view_dir=(0, 1, 0), up=(0, 2, 0))


def test_preview_scene_lookup(tmp_path, monkeypatch):
    repo_scene = mesh_render.preview_scene_path()
    assert repo_scene.name == "preview.xml" and repo_scene.parent.name == "scenes"
    shutil.copy(repo_scene, tmp_path / "preview.xml")
    monkeypatch.setenv("AHS_SCENES", str(tmp_path))
    assert mesh_render.preview_scene_path() == tmp_path / "preview.xml"
    # Neither $AHS_SCENES nor the shipped scenes (checkout or wheel) have one: a clear
    # error naming both places.
    import ahs.resources

    (tmp_path / "preview.xml").unlink()
    monkeypatch.setattr(ahs.resources, "_PACKAGE", tmp_path / "a" / "ahs")
    with pytest.raises(InputError, match="preview.xml"):
        mesh_render.preview_scene_path()
