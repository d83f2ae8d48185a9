"""Experiment configs (every shipped one loads) and the runner's reuse of finished tasks."""

from __future__ import annotations

import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from ahs.errors import InputError
from ahs.io.atomic import atomic_dir
from ahs.study.config import load_experiment
from ahs.study.runner import Task, run_tasks

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted((REPO / "experiments").glob("*.toml"))


def test_there_are_shipped_experiments():
    assert SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
@pytest.mark.parametrize("smoke", [False, True])
def test_every_shipped_config_loads(path, smoke):
    seqs = tomllib.loads(path.read_text()).get("sequences", [])
    if any(not (path.parent / q).is_dir() for q in seqs):
        with pytest.raises(InputError, match="no sequence folder"):
            load_experiment(path, smoke=smoke)
        pytest.skip("the real frames (../shared/data/real) are not beside this checkout")
    cfg = load_experiment(path, smoke=smoke)
    assert cfg.name == path.stem
    if smoke:
        full = load_experiment(path)
        assert cfg.simulate.frames <= full.simulate.frames


def test_parent_inheritance_and_overrides(tmp_path):
    (tmp_path / "base.toml").write_text(
        'name = "base"\nkind = "convergence"\nmethods = ["lifted"]\n[simulate]\nframes = 9\nsensor = "kinect_v1"\n')
    (tmp_path / "child.toml").write_text(
        'parent = "base.toml"\nname = "child"\n[simulate]\nframes = 4\n')
    cfg = load_experiment(tmp_path / "child.toml", ['methods=["lifted", "icp"]'])
    assert (cfg.name, cfg.methods, cfg.simulate.frames, cfg.simulate.sensor) == (
        "child", ("lifted", "icp"), 4, "kinect_v1")
    assert cfg.parent == "base.toml"


@pytest.mark.parametrize("text, needle", [
    ('name = "x"\nkind = "nope"', "kind must be one of"),
    ('name = "x"\nkind = "convergence"\nframez = 3', "unknown key framez"),
    ('name = "x"\nkind = "convergence"\n[simulate]\nframes = "many"', "simulate.frames"),
    ('name = "x"\nkind = "convergence"\n[fit]\nsolver = 1', "unknown key fit.solver"),
    ('name = "x"\nkind = "convergence"\nparent = "x.toml"', "loops back"),
    ('name = "x"\nkind = "comparison"\nmethods = ["lifted"]', "methods must be among correspondence"),
    ('name = "x"\nkind = "comparison"\nsample_methods = ["both"]', "not among the methods"),
    ('name = "x"\nkind = "comparison"\n[variants.a]\nmodel = { surface = "nurbs" }', "surface must be one of"),
    ('name = "x"\nkind = "comparison"\n[variants.a]\nfitt = 1', "unknown key variants.a.fitt"),
    ('name = "x"\nkind = "comparison"\n[sample]\nsampler = { walkerz = 3 }', "sample.sampler.walkerz"),
    ('name = "x"\nkind = "comparison"\nsequences = ["nowhere"]', "no sequence folder nowhere"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nframe_counts = [0]', "frame_counts must be >= 1"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nhands = ["middle"]', "simulate: unknown handedness"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nnoises = ["loud"]', "simulate: unknown noise model"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nsensor = "nope"', "simulate: unknown sensor"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nmotion_seed = -1', "motion_seed must be a non-negative"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nsubject_seeds = [1, -2]', "subject_seed must be a non-negative"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nsubject_seeds = []', "must not be empty"),
    ('name = "x"\nkind = "comparison"\n[simulate]\ndistance = 0.01', "distance must be between"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nreference_subject = { palm_width = 1.1 }',
     "add \"reference\" to simulators"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nsimulators = ["reference"]\ndistance = 0.7\n'
     'reference_subject = { palm_width = 9 }', "palm_width must be a number between"),
    ('name = "x"\nkind = "comparison"\n[simulate]\nsimulators = ["reference"]\ndistance = 0.7\n'
     'reference_subject = { "bone_scale.toe" = 1 }', "unknown bone"),
])
def test_bad_experiment_files_name_file_and_key(tmp_path, text, needle):
    p = tmp_path / "x.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=needle) as exc:
        load_experiment(p)
    assert "x.toml" in str(exc.value)


def _write(out: str, value: str) -> str:
    with atomic_dir(out) as d:
        (d / "value.txt").write_text(value)
    return out


def test_runner_reuses_finished_tasks_and_honours_dependencies(tmp_path):
    calls = []

    def fn(out, value):
        calls.append(value)
        return _write(out, value)

    def make():
        a = Task("a", fn, {"out": str(tmp_path / "a"), "value": "A"}, tmp_path / "a")
        b = Task("b", fn, {"out": str(tmp_path / "b"), "value": "B"}, tmp_path / "b", after=("a",))
        return [b, a]

    with ThreadPoolExecutor(2) as ex:
        run_tasks(make(), ex)
    assert calls == ["A", "B"]  # the dependency ran first
    with ThreadPoolExecutor(2) as ex:
        run_tasks(make(), ex)
    assert calls == ["A", "B"]  # nothing redone
    (tmp_path / "b").rename(tmp_path / "b_lost")  # as if killed before b finished
    with ThreadPoolExecutor(2) as ex:
        run_tasks(make(), ex)
    assert calls == ["A", "B", "B"]
    with ThreadPoolExecutor(2) as ex:
        run_tasks(make(), ex, force=True)
    assert calls == ["A", "B", "B", "A", "B"]


def test_only_a_task_that_runs_alone_may_fork_a_second_process(tmp_path):
    """The runner lets a fit use a child process (ahs.fit.forked) only when nothing
    else runs or is ready beside it; the process's own setting is restored after."""
    import threading

    from ahs.fit import forked

    seen = {}
    gate = threading.Barrier(2, timeout=30)

    def fn(out, value, wait):
        seen[value] = forked.allowed()
        if wait:
            gate.wait()  # c and d run at the same time
        return _write(out, value)

    def task(k, after=(), wait=False):
        return Task(k, fn, {"out": str(tmp_path / k), "value": k, "wait": wait}, tmp_path / k, after=after)

    before = forked.allowed()
    with ThreadPoolExecutor(2) as ex:
        run_tasks([task("a"), task("b", ("a",)), task("c", ("b",), True), task("d", ("b",), True)], ex)
    assert seen == {"a": True, "b": True, "c": False, "d": False}
    assert forked.allowed() == before


def test_jobs_sets_the_local_worker_count():
    from ahs.study.runner import make_executor

    for jobs, n_tasks, want in ((1, 5, 1), (3, 5, 3), (3, 2, 2)):
        ex, close = make_executor(None, n_tasks, jobs)
        try:
            assert ex._max_workers == want
        finally:
            close()
    with pytest.raises(InputError, match="--jobs"):
        make_executor(None, 5, 0)


def test_fixed_reference_subjects_reach_every_reference_sequence(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text('name = "x"\nkind = "comparison"\n[simulate]\nsimulators = ["template", "reference"]\n'
                 'distance = 0.7\nreference_subject = { palm_width = 1.15, "bone_scale.little_proximal" = 0.9 }\n')
    s = load_experiment(p).simulate
    specs = {c["simulator"]: s.spec(c) for c in s.grid()}
    assert specs["reference"]["subject_factors"] == (("bone_scale.little_proximal", 0.9), ("palm_width", 1.15))
    assert "subject_factors" not in specs["template"]
