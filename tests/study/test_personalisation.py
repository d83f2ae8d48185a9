"""Studies over both simulators and several sensors, the held-out subject split, the
``data.frames`` selection and split-half studies (``experiments/personalisation.toml``,
``experiments/real_split_half.toml``)."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ahs.errors import InputError
from ahs.study.config import load_experiment
from ahs.study.runner import run_experiment, study_root, study_sequences, study_tasks

REPO = Path(__file__).resolve().parents[2]
EXPERIMENTS = REPO / "experiments"
TINY_FIT = """
[fit]
data = { n_points = 100 }
correspondence = { stages = [{ name = "pose", unknowns = ["theta", "corr"], max_iterations = 2 }] }
"""


def _write(tmp: Path, text: str, name: str = "x.toml") -> Path:
    p = tmp / name
    p.write_text(text)
    return p


# -- the schema -------------------------------------------------------------------------------
def test_the_personalisation_study_is_a_balanced_grid_of_held_out_subjects():
    cfg = load_experiment(EXPERIMENTS / "personalisation.toml")
    s = cfg.simulate
    assert len(s.subject_seeds) >= 12 and not set(s.subject_seeds) & set(s.train_subject_seeds)
    assert set(cfg.methods) == {"correspondence", "both"} and not cfg.sampled_methods
    seqs = study_sequences(cfg, Path("/out"), EXPERIMENTS)
    # Every held-out subject, and only those, with both simulators.
    assert {q.subject for q in seqs} == set(s.subject_seeds)
    assert Counter(q.simulator for q in seqs) == {"template": len(s.subject_seeds), "reference": len(s.subject_seeds)}
    # Each hand x sensor combination gets as many subjects; every subject one combination.
    per_combo = Counter((q.hand, q.sensor) for q in seqs if q.simulator == "template")
    assert set(per_combo) == {(h, k) for h in ("left", "right") for k in ("sr300", "kinect_v2", "kinect_v1")}
    assert len(set(per_combo.values())) == 1
    assert all(q.frames == 15 and q.noise == "sensor" for q in seqs)
    names = [q.sid for q in seqs]
    assert len(set(names)) == len(names)
    assert names[:4] == ["s200_left_sr300", "s200_left_sr300_ref", "s201_left_kinect_v2", "s201_left_kinect_v2_ref"]
    assert study_root(cfg) == Path("outputs/personalisation")


def test_existing_configs_keep_their_grid_and_names():
    cfg = load_experiment(EXPERIMENTS / "fit_comparison.toml")
    assert cfg.simulate.simulators == ("template",) and cfg.simulate.sensors == ()
    seqs = study_sequences(cfg, Path("/out"), EXPERIMENTS)
    assert len(seqs) == 3 * 3 * 2 and seqs[0].sid == "s201_left_none_f4" and seqs[-1].sid == "s203_left_kinect_v1_f8"
    assert {(q.simulator, q.sensor) for q in seqs} == {("template", "sr300")}
    task = next(t for t in study_tasks(cfg, Path("/out"), EXPERIMENTS) if t.key.startswith("simulate "))
    assert task.kwargs["simulator"] == "template" and task.kwargs["spec"]["density"] == 3
    json.dumps(task.kwargs)  # JSON-able, for any executor


@pytest.mark.parametrize("simulate, names", [
    ('subject_seeds = [1]', ["s1_left"]),
    ('subject_seeds = [1]\nsensors = ["kinect_v2"]', ["s1_left"]),
    ('subject_seeds = [1]\nsensors = ["sr300", "kinect_v2"]\ndistance = 0.7', ["s1_left_sr300", "s1_left_kinect_v2"]),
    ('subject_seeds = [1]\nsimulators = ["reference"]', ["s1_left"]),
    ('subject_seeds = [1]\nsimulators = ["template", "reference"]', ["s1_left", "s1_left_ref"]),
    ('subject_seeds = [1, 2]\nhands = ["left", "right"]\ncycle = ["hands"]', ["s1_left", "s2_right"]),
    (('subject_seeds = [1]\nnoises = ["none"]\nframe_counts = [3]\nsensors = ["sr300", "kinect_v1"]\n'
      'simulators = ["template", "reference"]\ndistance = 0.7'),
     ["s1_left_none_f3_sr300", "s1_left_none_f3_sr300_ref", "s1_left_none_f3_kinect_v1", "s1_left_none_f3_kinect_v1_ref"]),
])
def test_sequence_names_get_a_suffix_only_where_the_study_has_several(tmp_path, simulate, names):
    cfg = load_experiment(_write(tmp_path, f'name = "x"\nkind = "comparison"\n[simulate]\n{simulate}\n'))
    assert [q.sid for q in study_sequences(cfg, tmp_path, tmp_path)] == names


def test_the_simulate_task_routes_to_the_reference_simulator_without_template_options(tmp_path):
    cfg = load_experiment(_write(tmp_path, 'name = "x"\nkind = "comparison"\n[simulate]\nsubject_seeds = [4]\n'
                                           'simulators = ["template", "reference"]\nframe_step = 4\nbackground = "none"\n'))
    sims = {t.kwargs["simulator"]: t.kwargs["spec"] for t in study_tasks(cfg, tmp_path, tmp_path)
            if t.key.startswith("simulate ")}
    assert set(sims) == {"template", "reference"}
    assert "density" not in sims["reference"] and sims["template"]["density"] == 3
    for spec in sims.values():
        assert (spec["subject_seed"], spec["frame_step"], spec["background"]) == (4, 4, "none")


@pytest.mark.parametrize("simulate, needle", [
    ('simulators = ["blender"]', "simulate.simulators: unknown simulator 'blender'"),
    ('simulators = []', "simulators must not be empty"),
    ('simulators = ["reference", "reference"]', "simulators has repeated entries"),
    ('sensors = ["sr300", "nope"]', "simulate: unknown sensor 'nope'"),
    ('subject_seeds = [1, 2]\ntrain_subject_seeds = [2, 3]', "must be disjoint.*both have \\[2\\]"),
    ('train_subject_seeds = [3, 3]', "train_subject_seeds has repeated seeds"),
    ('split = "train"', 'split = "train" needs train_subject_seeds'),
    ('split = "validation"\ntrain_subject_seeds = [5]', "split must be one of test, train"),
    ('cycle = ["hand"]', "cycle: unknown list 'hand'"),
    ('train_subject_seeds = [-1]', "subject_seed must be a non-negative"),
    ('sensors = ["kinect_v1"]\nsimulators = ["template", "reference"]\ndistance = 0.5',
     "distance must be between 0.65 and 3.85 m for the kinect_v1.*reference simulator"),
])
def test_bad_simulate_sections_are_one_line_errors(tmp_path, simulate, needle):
    p = _write(tmp_path, f'name = "x"\nkind = "comparison"\n[simulate]\n{simulate}\n')
    with pytest.raises(InputError, match=needle) as exc:
        load_experiment(p)
    assert "x.toml" in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("text, needle", [
    ('kind = "calibration"\nsplit_half = true', "split_half applies to comparison studies"),
    ('kind = "comparison"\nsplit_half = true\n[fit]\ndata = { frames = "odd" }', "fit.data.frames: split_half selects"),
    ('kind = "comparison"\n[fit]\ndata = { frames = "middle" }', "fit.data.frames must be one of all, even, odd"),
    ('kind = "comparison"\nsequences_in = ["x.toml"]', "sequences_in: x.toml is not a folder"),
    ('kind = "comparison"\nsequences_in = ["empty"]', "sequences_in: no sequence folder"),
    ('kind = "comparison"\nsequences_in = ["empty"]\n[simulate]\nsplit = "train"\ntrain_subject_seeds = [1]',
     "a study of real sequences has none"),
])
def test_bad_split_half_and_sequence_settings_are_one_line_errors(tmp_path, text, needle):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=needle) as exc:
        load_experiment(_write(tmp_path, f'name = "x"\n{text}\n'))
    assert "\n" not in str(exc.value)


# -- the held-out protocol --------------------------------------------------------------------
def test_only_held_out_subjects_run_unless_the_training_split_is_asked_for():
    path = EXPERIMENTS / "personalisation.toml"
    test, train = load_experiment(path), load_experiment(path, ['simulate.split="train"'])

    def seeds(c):
        return {q.subject for q in study_sequences(c, Path("/out"), EXPERIMENTS)}

    assert seeds(test) == set(test.simulate.subject_seeds)
    assert seeds(train) == set(test.simulate.train_subject_seeds)
    # Their own outputs folders: the training subjects never mix with the reported ones.
    assert study_root(test, "o").name == "personalisation" and study_root(train, "o").name == "personalisation_train"
    assert study_root(train, "o", smoke=True).name == "personalisation_train_smoke"
    smoke_train = load_experiment(path, ["simulate.split=train"], smoke=True)
    assert seeds(smoke_train) == {100}


# -- data.frames -----------------------------------------------------------------------------
def _tiny_sequence(path: Path, n: int, empty: tuple[int, ...] = ()) -> None:
    from ahs.io.sequence import write_sequence
    from ahs.imaging.presets import load_preset

    intr = dataclasses.replace(load_preset("sr300").intrinsics, width=16, height=12, cx=7.5, cy=5.5)
    depth = np.full((n, 12, 16), 0.5)
    depth[list(empty)] = 0.0
    write_sequence(path, intr, [f"{8 * i:03d}" for i in range(n)], depth)


def test_select_frames_keeps_the_folder_s_positions_even_past_a_skipped_frame(tmp_path):
    from ahs.fit.data import select_frames
    from ahs.io.sequence import read_sequence

    _tiny_sequence(tmp_path / "seq", 6, empty=(2,))
    with pytest.warns(UserWarning, match="016.png: skipped"):
        seq = read_sequence(tmp_path / "seq")
    even, idx = select_frames(seq, "even")
    assert even.stems == ("000", "032") and [st for st, _ in even.skipped] == ["016"]
    assert np.array_equal(even.raw, seq.raw[idx])
    odd, _ = select_frames(seq, "odd")
    assert odd.stems == ("008", "024", "040") and not odd.skipped
    assert select_frames(seq, "all")[0] is seq
    _tiny_sequence(tmp_path / "one", 1)
    with pytest.raises(InputError, match="data.frames = odd: no usable odd frame"):
        select_frames(read_sequence(tmp_path / "one"), "odd")


def test_data_frames_is_a_fit_setting():
    from ahs.fit.run import load_fit_config

    assert load_fit_config().data.frames == "all"
    assert load_fit_config(None, ['data.frames="even"']).data.frames == "even"
    with pytest.raises(InputError, match="data.frames must be one of all, even, odd"):
        load_fit_config(None, ["data.frames=first"])


# -- a tiny study over both simulators, each sequence's halves fitted separately --------------
@pytest.fixture(scope="module")
def both_simulators(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("both_simulators")
    path = _write(tmp, f"""
name = "both_sims"
kind = "comparison"
methods = ["correspondence"]
split_half = true
report = false
[simulate]
train_subject_seeds = [9]
subject_seeds = [5]
motion_seed = 2
frames = 4
simulators = ["template", "reference"]
{TINY_FIT}
""")
    summary = run_experiment(path, outputs=tmp)
    return path, tmp / "both_sims", summary


def test_a_study_simulates_with_both_simulators_and_summarises_per_simulator(both_simulators):
    _, root, summary = both_simulators
    tpl = json.loads((root / "sequences" / "s5_left" / "gt" / "params.json").read_text())
    ref = json.loads((root / "sequences" / "s5_left_ref" / "gt" / "params.json").read_text())
    assert tpl["format"] == "ahs-gt" and tpl["subject_seed"] == 5
    assert ref["format"] == "ahs-reference-gt" and ref["simulator"] == "reference" and ref["subject_seed"] == 5
    rows = summary["runs"]
    assert {r["fit"] for r in rows} == {"s5_left_even", "s5_left_odd", "s5_left_ref_even", "s5_left_ref_odd"}
    assert {(r["simulator"], r["sensor"]) for r in rows} == {("template", "sr300"), ("reference", "sr300")}
    assert all(r["frames"] == 2 and r["half"] in ("even", "odd") for r in rows)
    assert all(np.isfinite(r["E_d2m_mm"]) and r["rest_mean_mm"] is not None for r in rows)
    assert [(g["method"], g["simulator"], g["n"]) for g in summary["by_method"]] == [
        ("correspondence", "template", 2), ("correspondence", "reference", 2)]
    assert {g["simulator"] for g in summary["by_condition"]} == {"template", "reference"}
    assert summary["conditions"]["simulator"] == ["template", "reference"] and summary["split"] == "test"


def test_each_half_fits_its_own_frames(both_simulators):
    from ahs.fit.data import prepare_data

    _, root, _ = both_simulators
    even = json.loads((root / "fits" / "s5_left_even" / "result.json").read_text())
    odd = json.loads((root / "fits" / "s5_left_odd" / "result.json").read_text())
    assert even["stems"] == ["000", "016"] and odd["stems"] == ["008", "024"]
    assert (even["config"]["data"]["frames"], odd["config"]["data"]["frames"]) == ("even", "odd")
    assert prepare_data(root / "sequences" / "s5_left", n_points=100, frames="odd").stems == ("008", "024")


def test_the_split_half_summary_compares_the_halves(both_simulators):
    from ahs.study.summary import half_agreement

    _, root, summary = both_simulators
    halves = summary["split_half"]
    assert [(r["sequence"], r["simulator"]) for r in halves] == [("s5_left", "template"), ("s5_left_ref", "reference")]
    for r in halves:
        assert r["fits"] == {"even": f"{r['sequence']}_even", "odd": f"{r['sequence']}_odd"}
        assert 0 < r["rest_distance_mm"] < 20
        assert r["rest_distance_mm"] == pytest.approx(
            0.5 * (r["rest"]["even_to_odd"]["mean_mm"] + r["rest"]["odd_to_even"]["mean_mm"]))
        assert len(r["bone_diff_mm"]) == 20
        d = np.abs(list(r["bone_diff_mm"].values()))
        assert r["bone_diff_mean_mm"] == pytest.approx(d.mean()) and r["bone_diff_max_mm"] == pytest.approx(d.max())
        assert r["bone_diff_max_bone"] in r["bone_diff_mm"]
        assert r["E_d2m_even_mm"] > 0 and r["E_d2m_odd_mm"] > 0
    assert [(g["simulator"], g["n"]) for g in summary["split_half_groups"]] == [("template", 1), ("reference", 1)]
    # A fit against itself: the same model.
    same = half_agreement(root / "fits" / "s5_left_even", root / "fits" / "s5_left_even")
    assert same["rest_distance_mm"] < 1e-6 and same["bone_diff_max_mm"] == 0.0


def test_the_report_shows_simulators_and_the_split_half_table(both_simulators, tmp_path):
    from ahs.report.build import build_report

    _, root, _ = both_simulators
    html = build_report([root], tmp_path / "report").read_text()
    assert "Split-half consistency" in html and "Split-half agreement per sequence" in html
    assert "Accuracy and time per method and simulator" in html and "reference simulator" in html


def test_the_training_split_runs_into_its_own_folder(both_simulators):
    path, root, _ = both_simulators
    cfg = load_experiment(path, ["simulate.split=train"])
    train_root = study_root(cfg, root.parent)
    assert train_root.name == "both_sims_train"
    assert [q.sid for q in study_sequences(cfg, train_root, path.parent)] == ["s9_left", "s9_left_ref"]
    assert not train_root.exists()  # not run here; the test split's tree holds no training subject
    assert not list((root / "sequences").glob("s9_*"))


# -- real sequences that are not there --------------------------------------------------------
def test_a_study_whose_sequence_folders_are_absent_is_skipped_with_one_line(tmp_path, capsys):
    from ahs.cli import main

    p = _write(tmp_path, 'name = "gone"\nkind = "comparison"\nsequences_in = ["not_here"]\nsplit_half = true\n')
    assert load_experiment(p).sequences_in == ("not_here",)  # loads: absence is not a config error
    out = tmp_path / "outputs"
    assert main(["run", str(p), "--outputs", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == ("ahs: gone: skipped (no sequences: not_here not there (the real frames are "
                                    "not beside this checkout))")
    assert "skipping sequences_in not_here" in captured.err
    assert not out.exists()


def test_sequences_in_finds_every_sequence_folder(tmp_path):
    for name in ("b10", "b2", ".hidden"):
        _tiny_sequence(tmp_path / "real" / name, 2)
    (tmp_path / "real" / "notes").mkdir()
    p = _write(tmp_path, 'name = "r"\nkind = "comparison"\nsequences_in = ["real"]\nsplit_half = true\n'
                         'methods = ["correspondence", "both"]\n')
    cfg = load_experiment(p)
    seqs = study_sequences(cfg, tmp_path / "out", tmp_path)
    assert [q.sid for q in seqs] == ["b2", "b10"] and all(q.subject is None for q in seqs)
    keys = [t.key for t in study_tasks(cfg, tmp_path / "out", tmp_path)]
    assert keys[:4] == ["fit b2_even_correspondence", "fit b2_even_both", "fit b2_odd_correspondence",
                        "fit b2_odd_both"]
    both = next(t for t in study_tasks(cfg, tmp_path / "out", tmp_path) if t.key == "fit b2_odd_both")
    assert both.kwargs["start"].endswith("b2_odd_correspondence") and both.kwargs["fit"]["data"]["frames"] == "odd"
