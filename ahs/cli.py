"""The ``ahs`` command line.  Thin: parses arguments, calls the package, turns errors
into one line.

Bad input (:class:`ahs.errors.InputError`) prints ``ahs: error: <file>: <problem>``
and exits with status 2; ``--debug`` shows the traceback instead.  ``ahs`` without a
command prints the help on stdout and exits with status 0.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from ahs.version import __version__
from ahs.errors import InputError


FORCE_HELP = "replace an earlier output of the same kind in --out (never anything ahs did not write)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other bad input
        self.exit(2, f"ahs: error: {message}\n")


def _positive_int(text: str) -> int:
    """An argparse type: a whole number >= 1 (argparse turns the error into one line)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def _build_parser() -> argparse.ArgumentParser:
    # The fixed sets of values come from where the package defines them (light modules only).
    from ahs.bench import FIT_SIMULATORS
    from ahs.export import HANDS, POSES
    from ahs.fit.types import JACOBIANS, LIKELIHOOD_KINDS, METHODS
    from ahs.imaging.camera import HANDEDNESS
    from ahs.imaging.presets import preset_names
    from ahs.sensor.spec_checks import BACKGROUNDS, NOISES
    from ahs.study.config import SIMULATORS

    sensors = preset_names()
    # -q / -v on every command (ahs.progress): one parent parser that each command takes.
    common = _Parser(add_help=False)
    talk = common.add_mutually_exclusive_group()
    talk.add_argument("-q", "--quiet", action="store_true",
                      help="no progress on stderr, only warnings and errors (the result line on stdout stays)")
    talk.add_argument("-v", "--verbose", action="store_true",
                      help="more progress: every LM iteration and sampler checkpoint as a line")
    p = _Parser(prog="ahs", description="Analysis-by-synthesis hand modelling from depth sequences.")
    p.add_argument("--version", action="version", version=f"ahs {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    # Not required: bare ``ahs`` prints this help (stdout, exit 0; see main).
    sub = p.add_subparsers(dest="command", required=False, parser_class=_Parser)

    m = sub.add_parser("model", help="the hand model")
    msub = m.add_subparsers(dest="model_command", required=True, parser_class=_Parser)
    e = msub.add_parser("export", parents=[common], help="write control.ply and surface.ply (metres), with --gltf model.glb")
    e.add_argument("--out", required=True, type=Path, help="output folder")
    e.add_argument("--hand", default="left", choices=HANDS, help="%(choices)s (default %(default)s)")
    e.add_argument("--pose", default="rest", choices=POSES, help="%(choices)s (default %(default)s)")
    e.add_argument("--seed", type=int, default=0, help="seed of the random pose")
    e.add_argument("--density", type=int, default=3,
                   help="limit-surface samples per patch edge, density^2 triangles per face (default 3)")
    e.add_argument("--gltf", action="store_true",
                   help="also write model.glb: the template rigged (binary glTF 2.0, one keyframe in --pose)")
    e.add_argument("--force", action="store_true", help=FORCE_HELP)
    c = msub.add_parser("check", parents=[common], help="check surface.ply against an independent Loop subdivision")
    c.add_argument("dir", type=Path, help="a folder written by 'ahs model export'")
    c.add_argument("--levels", type=int, default=5, help="igl.loop levels (default 5)")

    s = sub.add_parser("simulate", parents=[common], help="write a simulated depth sequence with ground truth")
    s.add_argument("--out", required=True, type=Path, help="output sequence folder")
    s.add_argument("--subject-seed", type=int, default=0, help="seed of the subject's hand shape")
    s.add_argument("--motion-seed", type=int, default=0, help="seed of the calibration motion")
    s.add_argument("--frames", type=int, default=15, help="number of frames (default 15)")
    s.add_argument("--sensor", default="sr300", choices=sensors,
                   help="sensor preset: %(choices)s (default %(default)s)")
    s.add_argument("--hand", default="left", choices=HANDEDNESS, help="%(choices)s (default %(default)s)")
    s.add_argument("--noise", default="sensor", choices=NOISES,
                   help="noise model: %(choices)s (default sensor: the sensor preset's own)")
    s.add_argument("--background", default="wall", choices=BACKGROUNDS,
                   help="%(choices)s (default %(default)s)")
    s.add_argument("--no-forearm", action="store_true", help="leave out the forearm stub")
    s.add_argument("--density", type=int, default=None,
                   help="limit-surface samples per patch edge (default 3; template simulator only)")
    s.add_argument("--frame-step", type=int, default=8,
                   help="video frames (30 fps) between keyframes; stems are frame numbers (default 8)")
    s.add_argument("--simulator", default="template", choices=SIMULATORS,
                   help="template: the fitter's own hand model (default); reference: an independent one "
                        "(MakeHuman's full-resolution mesh and skinning, ahs/sensor/reference_sim.py)")
    s.add_argument("--distance", type=float, default=None,
                   help="z of the hand's centre in metres (reference simulator only; default: 0.3 m beyond the "
                        "sensor's near limit)")
    s.add_argument("--subject-factor", dest="subject_factors", action="append", default=[], metavar="FACTOR=VALUE",
                   help="set a factor of the subject instead of drawing it (reference simulator only; repeatable): "
                        "global_scale, palm_width, bone_scale[.BONE], finger_thickness[.FINGER], e.g. palm_width=1.15")
    s.add_argument("--image-scale", type=float, default=None,
                   help="image size factor of the sensor preset, e.g. 0.5 for QVGA (reference simulator only; default 1)")
    s.add_argument("--force", action="store_true", help=FORCE_HELP)

    g = sub.add_parser("segment", parents=[common], help="segment the hand in every frame of a sequence and save the masks")
    g.add_argument("seq", type=Path, help="a sequence folder (CONTRACT.md)")
    g.add_argument("--out", required=True, type=Path, help="folder for <stem>_mask.png and <stem>_overlay.png")
    g.add_argument("--force", action="store_true", help=FORCE_HELP)

    f = sub.add_parser("fit", parents=[common], help="fit the hand model to a depth sequence (CONTRACT.md outputs)")
    f.add_argument("seq", type=Path, help="a sequence folder (CONTRACT.md)")
    f.add_argument("--out", required=True, type=Path, help="the fit folder to write")
    f.add_argument("--method", default="correspondence", choices=METHODS,
                   help="correspondence (the paper's lifted LM), render (render-and-compare from the automatic initialisation) or both (the first refined by the second)")
    f.add_argument("--config", type=Path, default=None, help="a TOML file of settings ([data], [init], [correspondence], [render])")
    f.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting, e.g. correspondence.energy.sigma_x=0.25 (repeatable)")
    f.add_argument("--start", type=Path, default=None, metavar="FIT",
                   help="start from this earlier fit of the same sequence instead of the automatic "
                        "initialisation (with --method both: refine a correspondence fit)")
    f.add_argument("--force", action="store_true", help=FORCE_HELP)

    ev = sub.add_parser("evaluate", parents=[common],
                        help="score a fit against its sequence's ground truth again, with this version's metrics "
                             "(updates FIT/result.json metrics.gt)")
    ev.add_argument("fits", nargs="+", type=Path, metavar="FIT", help="fit folders written by ahs fit")
    ev.add_argument("--seq", type=Path, default=None,
                    help="the sequence (default: the one each fit's result.json records)")

    r = sub.add_parser("run", parents=[common], help="run (or resume) an experiment config")
    r.add_argument("config", type=Path, help="an experiments/*.toml file")
    r.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the tasks on this Dask distributed scheduler (e.g. tcp://host:8786); "
                        "default: local processes")
    r.add_argument("--jobs", type=_positive_int, default=None, metavar="N",
                   help="local worker processes (default: one per core; not with --scheduler)")
    r.add_argument("--force", action="store_true", help="redo finished tasks")
    r.add_argument("--no-report", action="store_true", help="do not build outputs/<name>/report/")
    r.add_argument("--smoke", action="store_true", help="the config's small [smoke] size")
    r.add_argument("--outputs", type=Path, default=Path("outputs"), help="outputs root (default outputs/)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting of the experiment (repeatable)")

    rp = sub.add_parser("report", parents=[common], help="build a self-contained HTML report from study or fit outputs")
    rp.add_argument("outputs", type=Path, nargs="+", help="study output folders (outputs/<name>) or fit folders")
    rp.add_argument("--out", type=Path, required=True, help="the report folder (index.html is written there)")
    rp.add_argument("--title", default=None, help="the report's title")
    rp.add_argument("--pdf", action="store_true", help="also print it to report.pdf (headless Chromium)")
    rp.add_argument("--force", action="store_true", help=FORCE_HELP)

    sm = sub.add_parser("sample", parents=[common], help="sample the shape posterior of a fit (writes FIT/posterior/)")
    sm.add_argument("fit", type=Path, help="a fit folder written by 'ahs fit'")
    sm.add_argument("--steps", type=int, default=None, help="ensemble steps (default 4000: about 60 tau of the default posterior)")
    sm.add_argument("--walkers", type=int, default=None, help="walkers (default 32)")
    sm.add_argument("--seed", type=int, default=None, help="seed of the sampler (default 0)")
    sm.add_argument("--likelihood", default=None, choices=LIKELIHOOD_KINDS,
                    help="points (linearised point-to-plane, default) or render (render-and-compare, slow)")
    sm.add_argument("--temperature", type=float, default=None, help="likelihood temperature (default 1)")
    sm.add_argument("--seq", type=Path, default=None, help="the fitted sequence, if it has moved")
    sm.add_argument("--config", type=Path, default=None, help="a TOML file ([sampler], [likelihood])")
    sm.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one setting, e.g. likelihood.frames=5 (repeatable)")
    sm.add_argument("--calibration", default=None, metavar="FILE",
                    help="widen the intervals for what the posterior cannot see: 'default' (the calibration "
                         "shipped with ahs for the fit's method, learnt on simulated training subjects), a file "
                         "written by 'ahs calibrate learn', or 'none' (default: default)")
    sm.add_argument("--force", action="store_true", help="replace the fit's earlier posterior/")

    cb = sub.add_parser("calibrate", help="learn or check the posterior's calibration on sampled fits with ground truth")
    csub = cb.add_subparsers(dest="calibrate_command", required=True, parser_class=_Parser)
    cl = csub.add_parser("learn", parents=[common],
                         help="learn a calibration from sampled training fits (each with posterior/ and gt/)")
    cl.add_argument("roots", type=Path, nargs="+", help="folders searched for sampled fits (e.g. a study's fits/)")
    cl.add_argument("--out", type=Path, required=True, help="the calibration file to write (JSON)")
    cl.add_argument("--note", default="", help="where the training fits came from (kept in the file)")
    cl.add_argument("--method", default=None, choices=METHODS,
                    help="the fit method of the training fits: the calibration is then applied to such fits "
                         "only (default: the method all training fits share)")
    cl.add_argument("--grouping", default="bone", choices=("bone", "kind", "all"),
                    help="bones that share a bias and discrepancy sd: each bone (both sides), each kind "
                         "(metacarpals, thumb and finger phalanges by segment), or all (default %(default)s)")
    cl.add_argument("--force", action="store_true", help="replace an earlier calibration file of ahs")
    cc = csub.add_parser("check", parents=[common],
                         help="coverage, sharpness and interval score of each method on sampled fits with ground truth")
    cc.add_argument("roots", type=Path, nargs="+", help="folders searched for sampled fits (held-out subjects)")
    cc.add_argument("--calibration", default="default", metavar="FILE",
                    help="the calibration to check ('default': the one shipped for the fits' method; 'none': "
                         "the posteriors' own intervals only)")
    cc.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    cc.add_argument("--force", action="store_true", help="replace an earlier --json file of ahs calibrate")

    b = sub.add_parser("bench", help="speed measurements")
    bsub = b.add_subparsers(dest="bench_command", required=True, parser_class=_Parser)
    br = bsub.add_parser("render", parents=[common], help="one render-and-compare frame-iteration against one BVH build")
    br.add_argument("--sensor", default="sr300", choices=sensors,
                    help="sensor preset of the simulated frame: %(choices)s (default %(default)s)")
    br.add_argument("--level", type=int, default=3, help="tessellation level of the rendered surface (default 3)")
    br.add_argument("--strides", type=int, nargs="+", default=[2, 4, 1],
                    help="render strides to measure (default 2 4 1: the fitter's 320x240, 160x120 and full "
                         "resolution)")
    br.add_argument("--repeats", type=int, default=20, help="timed repetitions (default 20)")
    br.add_argument("--threads", type=int, default=None, help="Dr.Jit threads (default: all cores)")
    br.add_argument("--jacobian", default="auto", choices=JACOBIANS,
                    help="Jacobian form timed (default auto: what the fitter uses at that resolution)")
    br.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    br.add_argument("--force", action="store_true", help="replace an earlier --json file of ahs bench")
    bs = bsub.add_parser("sample", parents=[common], help="log-probability evaluations and effective samples per second")
    bs.add_argument("--steps", type=int, default=600, help="ensemble steps of the timed run (default 600)")
    bs.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    bs.add_argument("--force", action="store_true", help="replace an earlier --json file of ahs bench")
    bf = bsub.add_parser("fit", parents=[common], help="a whole personalisation fit of a simulated sequence: time per stage and "
                                     "per LM iteration, and the accuracy reached")
    bf.add_argument("--frames", type=int, nargs="+", default=[15, 5], metavar="N",
                    help="frame counts, each simulated and fitted on its own, the larger first (default 15 5)")
    bf.add_argument("--method", default="both", choices=METHODS,
                    help="the fit timed, as ahs fit --method (default both)")
    bf.add_argument("--simulator", default="reference", choices=FIT_SIMULATORS,
                    help="reference: an independent hand (default); template: the fitter's own model")
    bf.add_argument("--subject-seed", type=int, default=900, help="seed of the subject's hand shape (default 900)")
    bf.add_argument("--motion-seed", type=int, default=900, help="seed of the motion (default 900)")
    bf.add_argument("--config", type=Path, default=None, help="a TOML file of fit settings, as ahs fit --config")
    bf.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one fit setting, as ahs fit --set, e.g. data.n_points=100 (repeatable)")
    bf.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="keep the sequences and fits in DIR (a new or empty folder; default: a temporary one)")
    bf.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    bf.add_argument("--force", action="store_true", help="replace an earlier --json file of ahs bench")

    d = sub.add_parser("demo", parents=[common], help="the main job: experiments/quickstart.toml (simulate, fit, sample, report)")
    d.add_argument("--outputs", type=Path, default=Path("outputs"), help="outputs root (default outputs/)")
    return p


def _model_export(args: argparse.Namespace) -> int:
    from ahs.export import export_model

    info = export_model(args.out, args.hand, args.pose, args.seed, args.density, force=args.force,
                        gltf=args.gltf)
    print(
        f"ahs: wrote {args.out}/control.ply ({info['control']['vertices']} vertices, "
        f"{info['control']['faces']} faces) and surface.ply ({info['surface']['vertices']} vertices, "
        f"{info['surface']['faces']} faces){' and model.glb' if args.gltf else ''}, {args.hand} hand, "
        f"{args.pose} pose"
    )
    return 0


def _model_check(args: argparse.Namespace) -> int:
    from ahs.io.ply import read_ply
    from ahs.model.limit_check import check_on_limit_surface

    ctrl = read_ply(args.dir / "control.ply")
    surf = read_ply(args.dir / "surface.ply")
    res = check_on_limit_surface(ctrl.vertices, ctrl.faces, surf.vertices, args.levels)
    print(f"ahs: surface.ply to the limit surface of control.ply ({args.levels} levels of igl.loop): {res.line()}")
    return 0


def _factor_pair(text: str) -> tuple[str, float]:
    """``FACTOR=VALUE`` of ``--subject-factor`` (checked further by the simulator)."""
    key, eq, value = text.partition("=")
    try:
        if not eq or not key.strip():
            raise ValueError
        return key.strip(), float(value)
    except ValueError:
        raise InputError(f"--subject-factor: expected FACTOR=NUMBER, got {text!r}") from None


def _simulate(args: argparse.Namespace) -> int:
    if args.simulator == "reference":
        from ahs.sensor.reference_sim import ReferenceSpec, simulate_reference_sequence

        if args.density is not None:  # the reference hand is a triangle mesh, rendered as it is
            raise InputError("--density applies to --simulator template only (the reference hand is "
                             "rendered as its triangle mesh, without subdivision)")
        spec = ReferenceSpec(
            subject_seed=args.subject_seed, motion_seed=args.motion_seed, frames=args.frames,
            sensor=args.sensor, hand=args.hand, noise=args.noise, background=args.background,
            distance=args.distance, frame_step=args.frame_step, forearm=not args.no_forearm,
            image_scale=1.0 if args.image_scale is None else args.image_scale,
            subject_factors=tuple(_factor_pair(f) for f in args.subject_factors),
        )
        p = simulate_reference_sequence(args.out, spec, force=args.force)
        print(f"ahs: wrote {args.out} ({args.frames} frames, {p['sensor']} {p['image_size'][0]}x"
              f"{p['image_size'][1]}, {args.hand} hand, reference simulator, subject {args.subject_seed}: "
              f"{p['subject']['wrist_to_middle_tip_mm']:.0f} mm from wrist to middle fingertip)")
        return 0
    from ahs.sensor.simulate import SimulationSpec, simulate_sequence

    for opt, val in (("--image-scale", args.image_scale), ("--distance", args.distance),
                     ("--subject-factor", args.subject_factors or None)):
        if val is not None:
            raise InputError(f"{opt} applies to --simulator reference only")
    spec = SimulationSpec(
        subject_seed=args.subject_seed, motion_seed=args.motion_seed, frames=args.frames,
        sensor=args.sensor, hand=args.hand, noise=args.noise, background=args.background,
        forearm=not args.no_forearm, density=3 if args.density is None else args.density,
        frame_step=args.frame_step,
    )
    p = simulate_sequence(args.out, spec, force=args.force)
    print(f"ahs: wrote {args.out} ({args.frames} frames, {p['sensor']}, {args.hand} hand, "
          f"subject {args.subject_seed}: {p['subject']['hand_length_mm']:.0f} mm long)")
    return 0


def _segment(args: argparse.Namespace) -> int:
    from ahs.io.outputs import check_output
    from ahs.io.sequence import read_sequence
    from ahs.segment import no_hand_summary, save_masks, segment_frames

    check_output(args.out, "masks", args.force, inputs=(args.seq,))
    seq = read_sequence(args.seq)
    masks, _, failed = segment_frames(seq)
    if len(failed) == len(seq.stems):
        raise InputError(f"no usable frame: no hand found in any frame ({no_hand_summary(seq, failed)})", seq.path)
    for stem, why in failed.items():
        warnings.warn(f"{seq.frame_path(seq.stems.index(stem))}: {why}; its mask is empty")
    save_masks(seq, masks, args.out, force=args.force)
    px = masks.reshape(len(masks), -1).sum(axis=1)
    print(f"ahs: segmented {len(seq.stems)} frames of {args.seq} (hand pixels {px.min()}-{px.max()}"
          + (f"; {len(failed)} without a hand" if failed else "") + f"); masks and overlays in {args.out}")
    return 0


def _fit(args: argparse.Namespace) -> int:
    from ahs.fit.run import load_fit_config, run_fit

    cfg = load_fit_config(args.config, args.overrides)
    m = run_fit(args.seq, args.out, args.method, cfg, quiet=args.quiet, start=args.start, force=args.force)
    line = f"ahs: wrote {args.out}: E_d2m {m['E_d2m_mm']:.2f} mm, E_m2d {m['E_m2d_px']:.2f} px"
    gt = m.get("gt") or {}

    def mm(key: str) -> str | None:
        v = gt.get(key)
        return f"{v:.2f} mm" if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    parts = []
    if mm("surface_mean_mm"):
        parts.append(f"posed surface {mm('surface_mean_mm')}")
    if mm("rest_mean_mm"):
        base = f" (best-scaled template {mm('scaled_template_rest_mean_mm')})" if mm("scaled_template_rest_mean_mm") else ""
        parts.append(f"rest model {mm('rest_mean_mm')}{base}")
    if mm("bone_length_mae_mm"):
        parts.append(f"bone lengths {mm('bone_length_mae_mm')} (signed {mm('bone_length_signed_mm')})")
    if parts:
        line += "; against ground truth: " + ", ".join(parts)
    if gt.get("beats_scaled_template") is False:
        line += "; the personalised model is WORSE than the best-scaled template"
    print(line)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from ahs.fit.run import evaluate_fit

    if args.seq is not None and len(args.fits) > 1:
        raise InputError("--seq names one sequence: give one fit with it", args.seq)
    failed = 0
    for fit in args.fits:
        try:
            gt = evaluate_fit(fit, args.seq, quiet=args.quiet)
        except InputError as exc:  # one line per fit that cannot be scored; the others still are
            if len(args.fits) == 1:
                raise
            print(f"ahs: error: {exc}", file=sys.stderr)
            failed += 1
            continue
        share = gt.get("proportions_recovered")
        print(f"ahs: scored {fit}: rest model "
              + (f"{gt['rest_mean_mm']:.2f} mm" if gt.get("rest_mean_mm") is not None else "n/a")
              + (f" (best-scaled template {gt['scaled_template_rest_mean_mm']:.2f} mm)"
                 if gt.get("scaled_template_rest_mean_mm") is not None else "")
              + (f", bone lengths {gt['bone_length_mae_mm']:.2f} mm (signed {gt['bone_length_signed_mm']:+.2f} mm)"
                 if gt.get("bone_length_mae_mm") is not None else "")
              + (f", proportions recovered {share:.2f}" if share is not None else ""))
    return 2 if failed else 0


def _run(args: argparse.Namespace) -> int:
    from ahs.api import run_and_report

    if not args.config.is_file():
        raise InputError("no such experiment file", args.config)
    summary = run_and_report(args.config, args.overrides, force=args.force, smoke=args.smoke,
                             outputs=args.outputs, scheduler=args.scheduler, jobs=args.jobs,
                             report=False if args.no_report else None)
    if summary.get("skipped"):
        print(f"ahs: {summary['experiment']}: skipped ({summary['skipped']})")
        return 0
    line = f"ahs: {summary['experiment']}: {len(summary['runs'])} runs summarised"
    if summary.get("report"):
        line += f"; report: {summary['report']}"
    print(line)
    return 0


def _report(args: argparse.Namespace) -> int:
    from ahs.report.build import build_report

    index = build_report(args.outputs, args.out, title=args.title, pdf=args.pdf, force=args.force)
    print(f"ahs: wrote {index}" + (f" and {index.parent / 'report.pdf'}" if args.pdf else ""))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from ahs.resources import shipped_dir

    config = shipped_dir("experiments") / "quickstart.toml"
    if not config.is_file():
        raise InputError("the quickstart config is not there (it ships in experiments/ and in the wheel)", config)
    args.config, args.force, args.smoke, args.scheduler, args.no_report = config, False, False, None, False
    args.overrides, args.jobs = [], None
    return _run(args)


def _sample(args: argparse.Namespace) -> int:
    from ahs.api import sample_posterior

    doc = sample_posterior(args.fit, args.config, args.overrides, steps=args.steps, walkers=args.walkers,
                           seed=args.seed, likelihood=args.likelihood, temperature=args.temperature,
                           seq=args.seq, force=args.force, quiet=args.quiet, calibration=args.calibration)
    tag = "calibrated" if doc.get("calibration", {}).get("method") == "discrepancy" else "mcmc"
    sd = ", ".join(f"{k} {v[tag]['sd']:.2f}" for k, v in doc["quantities"].items())
    print(f"ahs: wrote {args.fit}/posterior: {doc['iterations']} steps, tau_max {doc['tau_max']:.1f}, "
          f"{'calibrated ' if tag == 'calibrated' else ''}sd (mm): {sd}")
    return 0


def _calibrate_learn(args: argparse.Namespace) -> int:
    from ahs.infer import calibration as cal
    from ahs.io.atomic import write_json
    from ahs.io.outputs import check_file_output

    check_file_output(args.out, cal.FORMAT, args.force, option="--out")
    cases = cal.collect_cases(args.roots)
    methods = sorted(set(cases.method))
    method = args.method or (methods[0] if len(methods) == 1 else None)
    if method is None:
        raise InputError(f"the training fits mix the methods {', '.join(methods)}: pass --method, "
                         "or learn from one method's fits")
    cases = cases.select(cases.method == method)
    fits = sorted(set(cases.fit))
    learnt = cal.learn(cases, source={"note": args.note, "method": method or None, "fits": fits,
                                      "roots": [str(r) for r in args.roots]}, grouping=args.grouping)
    write_json(args.out, learnt.to_dict())
    b, q = learnt.bones.of("all"), learnt.quantities.of("all")
    print(f"ahs: wrote {args.out}: {len(fits)} fits, {len(cases)} cases; pooled bias / discrepancy sd (mm): "
          f"bones {b[0]:+.2f} / {b[1]:.2f}, derived lengths {q[0]:+.2f} / {q[1]:.2f}")
    return 0


def _calibrate_check(args: argparse.Namespace) -> int:
    from ahs.infer import calibration as cal
    from ahs.io.atomic import write_json
    from ahs.io.outputs import check_file_output

    if args.json is not None:
        check_file_output(args.json, "ahs-calibration-check", args.force)
    path = None if args.calibration in ("default", "none") else Path(args.calibration)
    calib = None if path is None else cal.read_calibration(path)  # a bad file before any work
    cases = cal.collect_cases(args.roots)
    methods = sorted(set(cases.method))
    if args.calibration == "default":
        from ahs.infer.posterior import resolve_calibration

        got = resolve_calibration("default", methods[0]) if len(methods) == 1 else None
        if not isinstance(got, tuple):
            raise InputError(f"fits of --method {', '.join(methods) or '?'}: no shipped calibration for them "
                             "(pass --calibration FILE or none)")
        calib, path = got[0], cal.default_calibration_path(methods[0])
    res = cal.evaluate(cases, calib)
    print(f"{'':12s}{'method':12s}{'50 % interval holds truth':>34s}{'90 % interval holds truth':>34s}"
          f"{'half-width 90 % (mm)':>22s}")
    for part, r in res.items():
        for name, row in r.items():
            if not isinstance(row, dict):
                continue
            cells = []
            for lv in ("0.5", "0.9"):
                c = row[lv]["coverage"]
                cells.append(f"{c['hits']:>5d}/{c['n']:<5d}{c['rate']:6.1%} [{c['ci95'][0]:.0%}, {c['ci95'][1]:.0%}]")
            print(f"{part:12s}{name:12s}{cells[0]:>34s}{cells[1]:>34s}{row['0.9']['median_half_width']:>22.2f}")
    if args.json is not None:
        write_json(args.json, {"format": "ahs-calibration-check", "calibration": None if calib is None else str(path),
                               "roots": [str(r) for r in args.roots], "results": res})
    return 0


def _bench_sample(args: argparse.Namespace) -> int:
    from ahs.bench import main_sample

    if args.steps < 50:
        raise InputError("--steps must be at least 50")
    _check_bench_json(args)
    return main_sample(args)


def _bench_render(args: argparse.Namespace) -> int:
    from ahs.bench import main_render

    if args.repeats < 1 or any(k < 1 for k in args.strides) or not 1 <= args.level <= 8:
        raise InputError("--repeats and --strides must be >= 1 and --level 1..8")
    _check_bench_json(args)
    return main_render(args)


def _bench_fit(args: argparse.Namespace) -> int:
    from ahs.bench import main_fit
    from ahs.fit.run import load_fit_config

    if any(not 1 <= n <= 1000 for n in args.frames):
        raise InputError("--frames: each frame count must be between 1 and 1000")
    load_fit_config(args.config, args.overrides)  # bad settings fail before any work
    _check_bench_json(args)
    return main_fit(args)


def _check_bench_json(args: argparse.Namespace) -> None:
    from ahs.bench import BENCH_FORMAT
    from ahs.io.outputs import check_file_output

    if args.json is not None:
        check_file_output(args.json, BENCH_FORMAT, args.force)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """Warnings as ``ahs: warning: <message>``, one line each (no source line)."""
    text = " ".join(str(message).split())
    print(f"ahs: warning: {text}", file=sys.stderr if file is None else file, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # bare ``ahs`` (or only ``--debug``): the help, not an error
        parser.print_help(sys.stdout)
        return 0
    if not args.debug:
        warnings.showwarning = _one_line_warning
    from ahs import progress

    # For this command (and its worker processes) only: main() called in a process
    # that goes on (a notebook, the tests) leaves the level as it found it.
    with progress.at_level(progress.QUIET if getattr(args, "quiet", False)
                           else progress.VERBOSE if getattr(args, "verbose", False) else progress.NORMAL):
        return _dispatch(args)


def _dispatch(args: argparse.Namespace) -> int:
    handlers = {
        ("model", "export"): _model_export,
        ("model", "check"): _model_check,
        ("simulate", None): _simulate,
        ("segment", None): _segment,
        ("fit", None): _fit,
        ("evaluate", None): _evaluate,
        ("run", None): _run,
        ("report", None): _report,
        ("demo", None): _demo,
        ("bench", "render"): _bench_render,
        ("bench", "sample"): _bench_sample,
        ("bench", "fit"): _bench_fit,
        ("sample", None): _sample,
        ("calibrate", "learn"): _calibrate_learn,
        ("calibrate", "check"): _calibrate_check,
    }
    key = (args.command, getattr(args, "model_command", None) or getattr(args, "bench_command", None)
           or getattr(args, "calibrate_command", None))
    try:
        return handlers[key](args)
    except InputError as exc:
        if args.debug:
            raise
        print(f"ahs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ahs: interrupted; finished work is kept, run the same command again to resume", file=sys.stderr)
        return 130
    except FloatingPointError as exc:
        if args.debug:
            raise
        print(f"ahs: error: numerical failure: {exc} (rerun with --debug for the traceback)", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback under --debug
        if args.debug:
            raise
        text = " ".join(str(exc).split())
        print(f"ahs: internal error: {type(exc).__name__}: {text} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
