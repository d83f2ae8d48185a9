"""A frame that is not the hand where the others are must not drag them with it.

The supplement's motion term is quadratic and the data term robust: without the cut of
:func:`ahs.fit.data.motion_gaps`, a frame whose depth is eight times too far (here the
2-frame sequence below) pulled the good frame about 2.9 m off its own hand points
(E_d2m 2940 mm there with this short fit, 1.2 mm with the cut).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from PIL import Image

from ahs.fit.run import load_fit_config, run_fit
from ahs.sensor.simulate import SimulationSpec, simulate_sequence

QUICK = ["data.n_points=150",
         "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=4,silhouette=true},"
         "{name='shape',unknowns=['theta','corr','core','kappa','inst'],max_iterations=3,silhouette=true}]"]


@pytest.fixture(scope="module")
def far_frame(tmp_path_factory):
    seq = tmp_path_factory.mktemp("outlier") / "seq"
    simulate_sequence(seq, SimulationSpec(subject_seed=0, frames=2), quiet=True)
    (seq / "gt").rename(seq.parent / "gt_aside")  # a user's sequence: no truth
    png = seq / "000.png"
    z = np.asarray(Image.open(png)).astype(np.int64)
    Image.fromarray(np.minimum(z * 8, 65535).astype(np.uint16)).save(png)
    return seq


def test_a_far_frame_does_not_drag_the_good_one(far_frame, tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = run_fit(far_frame, tmp_path / "fit", "correspondence", load_fit_config(None, QUICK), quiet=True)
    lines = [str(w.message) for w in caught]
    per = {s: v["E_d2m_mm"] for s, v in m["per_frame"].items()}
    assert per["008"] < 3.0, per  # the good frame fits its own hand
    assert (tmp_path / "fit" / "result.json").is_file()
    assert any("008.png" in s and "motion term does not tie" in s for s in lines), lines
    # Only the bad frame may be named as poorly fitted (this short fit leaves it 3.3 mm
    # from its points against the good frame's 1.2 mm).
    poor = [s for s in lines if "its pose may be wrong" in s]
    assert all("000.png" in s for s in poor), lines
