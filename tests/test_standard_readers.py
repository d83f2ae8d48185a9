"""Every file that ``ahs fit``, ``ahs sample`` and ``ahs report`` write opens in its
field's standard reader: PLY in libigl and pymeshlab, glTF in pygltflib, the chain in
emcee's HDF5 backend, the posterior in ArviZ, JSON strictly, PNG in Pillow, the report
in an HTML parser.  A file of a kind with no reader here fails the test, so a new
output comes with its reader."""

from __future__ import annotations

import json
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from ahs.cli import main

MARKER = ".ahs-output.json"


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    """A real fit (3 frames, correspondence, small), its posterior and its report."""
    root = tmp_path_factory.mktemp("readers")
    seq, fit, rep = root / "seq", root / "fit", root / "report"
    assert main(["simulate", "--out", str(seq), "--frames", "3", "--subject-seed", "4", "-q"]) == 0
    assert main(["fit", str(seq), "--out", str(fit), "-q", "--set", "data.n_points=120",
                 "--set", "correspondence.stages=[{name='pose', unknowns=['theta', 'corr'], max_iterations=3}, "
                 "{name='shape', unknowns=['theta', 'corr', 'core', 'kappa', 'inst'], max_iterations=3}]"]) == 0
    assert main(["sample", str(fit), "--steps", "120", "--walkers", "16", "-q"]) == 0
    assert main(["report", str(fit), "--out", str(rep), "-q"]) == 0
    return fit, rep


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


def _ply_in_other_processes(paths: list[Path]) -> dict[str, dict]:
    """libigl and pymeshlab read each PLY in a child process (a reader that aborts, as
    libigl once did on a PLY with face colours, fails the test instead of the suite)."""
    code = r"""
import json, sys
import igl, pymeshlab
out = {}
for p in sys.argv[1:]:
    v, f = igl.read_triangle_mesh(p)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(p)
    m = ms.current_mesh()
    q = m.vertex_scalar_array() if m.has_vertex_scalar() else None
    out[p] = {"igl": [int(v.shape[0]), int(f.shape[0])], "meshlab": [m.vertex_number(), m.face_number()],
              "quality": None if q is None else [float(q.min()), float(q.max())]}
print(json.dumps(out))
"""
    r = subprocess.run([sys.executable, "-c", code, *map(str, paths)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _strict_json(path: Path):
    def no_constant(name: str):
        raise ValueError(f"{path.name}: {name} is not JSON")

    return json.loads(path.read_text(), parse_constant=no_constant)


def test_every_output_file_has_a_standard_reader(outputs):
    fit, rep = outputs
    known = {".ply", ".json", ".glb", ".h5", ".nc", ".png", ".html"}
    for folder in (fit, rep):
        for p in _files(folder):
            assert p.suffix in known, f"{p.relative_to(folder)}: no standard reader tested for this kind of file"


def test_ply_files_open_in_libigl_and_pymeshlab(outputs):
    fit, _ = outputs
    plys = [p for p in _files(fit) if p.suffix == ".ply"]
    assert {"control.ply", "rest.ply", "surface_sd.ply"} <= {p.name for p in plys}
    assert any(p.parent.name == "frames" for p in plys)
    res = _ply_in_other_processes(plys)
    for p in plys:
        r = res[str(p)]
        assert r["igl"] == r["meshlab"] and r["igl"][0] > 100 and r["igl"][1] > 100, (p.name, r)
    sd = res[str(fit / "posterior" / "surface_sd.ply")]
    summary = _strict_json(fit / "posterior" / "summary.json")
    assert sd["quality"] is not None and sd["quality"][0] >= 0  # the sd as MeshLab's vertex quality
    assert sd["quality"][1] == pytest.approx(summary["surface_sd_mm"]["max"], rel=1e-5)


def test_json_files_are_strict_json(outputs):
    fit, rep = outputs
    for p in _files(fit) + _files(rep):
        if p.suffix == ".json":
            assert isinstance(_strict_json(p), dict), p
    joints = _strict_json(fit / "joints.json")
    assert len(joints["layout"]) == len(joints["rest"]) == 21
    assert all(np.shape(v) == (21, 3) for v in joints["frames"].values())


def test_model_glb_opens_in_pygltflib(outputs):
    import pygltflib

    fit, _ = outputs
    g = pygltflib.GLTF2().load(str(fit / "model.glb"))
    assert g.asset.version == "2.0"
    (skin,) = g.skins
    result = _strict_json(fit / "result.json")
    assert len(skin.joints) == len(result["parameters"]["shape"]["bone_names"])
    (mesh,) = g.meshes
    attrs = mesh.primitives[0].attributes
    assert attrs.JOINTS_0 is not None and attrs.WEIGHTS_0 is not None
    n_frames = len(result["frames"]) if "frames" in result else len(list((fit / "frames").glob("*.ply")))
    (anim,) = g.animations
    times = g.accessors[anim.samplers[0].input]
    assert times.count == n_frames


def test_chain_h5_opens_with_emcee_defaults(outputs):
    import emcee

    fit, _ = outputs
    b = emcee.backends.HDFBackend(str(fit / "posterior" / "chain.h5"), read_only=True)
    assert b.get_chain().shape == (120, 16, 7)
    assert np.all(np.isfinite(b.get_log_prob()))
    assert b.iteration == 120


def test_posterior_nc_opens_in_arviz_with_units_and_a_log_likelihood(outputs):
    import arviz as az

    from ahs.fit.result import read_fit
    from ahs.infer.shape_space import NAMES, QUANTITY_NAMES, ShapeSpace
    from ahs.model.hand import load_hand

    fit, _ = outputs
    idata = az.from_netcdf(fit / "posterior" / "posterior.nc")
    assert {"posterior", "log_likelihood", "sample_stats"} <= set(idata.groups())
    post = idata.posterior
    result = _strict_json(fit / "result.json")
    bones = result["parameters"]["shape"]["bone_names"]
    assert list(post["bone"].values) == bones and list(post["quantity"].values) == list(QUANTITY_NAMES)
    assert post["bone_length"].attrs["units"] == "mm" and post["length"].attrs["units"] == "mm"
    for name in NAMES:
        assert post[name].attrs["units"] == "1" and post[name].attrs["description"]
    # The summary's draws (burn-in dropped, thinned), and the metadata says which.
    steps = np.arange(post.attrs["burn_in"], 120, post.attrs["thin"])
    assert list(post["draw"].values) == list(steps) and post.sizes["chain"] == 16
    assert post.sizes["chain"] * post.sizes["draw"] == _strict_json(fit / "posterior" / "summary.json")["n_samples"]
    # Bone lengths are the draws' own: at z the fit's lengths times the group factors.
    fr = read_fit(fit)
    space = ShapeSpace.around(load_hand(fr.handedness), fr.params)
    Z = np.stack([post[n].values for n in NAMES], axis=-1)  # (chain, draw, 7)
    np.testing.assert_allclose(post["bone_length"].values[3, 5], space.bone_lengths_mm(Z[3, 5]), rtol=1e-5)
    # The frames' log-likelihoods and the prior add up to the density the sampler used.
    ll = idata.log_likelihood["depth"].values.sum(axis=-1)
    lp = idata.sample_stats["lp"].values
    prior = space.log_prior(Z.reshape(-1, 7)).reshape(lp.shape)
    np.testing.assert_allclose(ll + prior, lp, rtol=1e-5, atol=1e-2)
    assert list(idata.log_likelihood["frame"].values) == [p.stem for p in sorted((fit / "frames").glob("*.ply"))]
    s = az.summary(idata, var_names=["bone_length"], kind="stats")
    assert len(s) == len(bones)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # few frames: ArviZ warns about the Pareto k
        loo = az.loo(idata)
    assert np.isfinite(loo.elpd_loo)


def test_png_files_open_in_pillow(outputs):
    from PIL import Image

    fit, rep = outputs
    pngs = [p for p in _files(fit) + _files(rep) if p.suffix == ".png"]
    assert pngs
    for p in pngs:
        with Image.open(p) as im:
            im.verify()


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.srcs: list[str] = []

    def handle_starttag(self, tag, attrs) -> None:
        for k, v in attrs:
            if k in ("src", "href") and v:
                self.srcs.append(v)


def test_the_report_is_one_html_file_that_needs_nothing_else(outputs):
    _, rep = outputs
    parser = _Collect()
    parser.feed((rep / "index.html").read_text())
    parser.close()
    images = [s for s in parser.srcs if s.startswith("data:image/")]
    assert images, "no embedded figure"
    external = [s for s in parser.srcs if s.startswith(("http:", "https:", "//"))]
    assert not external, external


def test_the_fit_report_shows_the_hand_in_3d_coloured_by_its_posterior_sd(outputs):
    import base64
    import re

    from ahs.io.ply import read_ply

    fit, rep = outputs
    html = (rep / "index.html").read_text()
    (data,) = re.findall(r'ahsMeshView\("[^"]+", (\{.*?\})\);</script>', html)
    d = json.loads(data)
    sd = read_ply(fit / "posterior" / "surface_sd.ply")
    assert d["n"] == len(sd.vertices)
    idx = np.frombuffer(base64.b64decode(d["indices"]), "<u4").reshape(-1, 3)
    assert np.array_equal(idx, sd.faces)
    colours = np.frombuffer(base64.b64decode(d["colours"]), np.uint8).reshape(-1, 3)
    assert len(np.unique(colours, axis=0)) > 10  # coloured by the sd, not one colour
    assert "posterior standard deviation" in html


def test_the_report_draws_the_masks_the_fit_saw_without_segmenting_again(outputs, tmp_path, monkeypatch):
    """A fit keeps its hand masks (masks/<stem>.png), and the report shows those: the
    sequence is not segmented again (which, strict, could fail on a frame the fit had
    skipped); a fit without them still gets its report from a fresh segmentation."""
    import shutil

    import ahs.segment
    from ahs.report import build

    fit, _ = outputs
    stems = json.loads((fit / "result.json").read_text())["stems"]
    assert sorted(p.stem for p in (fit / "masks").glob("*.png")) == sorted(stems)

    def refuse(*a, **k):
        raise AssertionError("the report segmented the sequence again")

    monkeypatch.setattr(ahs.segment, "segment_sequence", refuse)
    build._segmented.cache_clear()
    assert main(["report", str(fit), "--out", str(tmp_path / "rep"), "-q"]) == 0
    old = tmp_path / "old_fit"
    shutil.copytree(fit, old)
    shutil.rmtree(old / "posterior", ignore_errors=True)
    shutil.rmtree(old / "masks")
    with pytest.raises(AssertionError, match="segmented the sequence again"):
        build.build_report([old], tmp_path / "rep2")
