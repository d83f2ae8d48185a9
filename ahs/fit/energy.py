"""The energy of Taylor et al. CVPR 2014, as residuals with sparse analytic Jacobians.

Weights are the supplement's (``supplementary-user-specific-hand-modeling.md``, sec. 2):
sigma_x 0.3, lambda_norm 0.1, lambda_core 3, lambda_inst 2.5, lambda_skeleton 0.5,
lambda_L2 0.05 (200 here: see "L2" below), lambda_prior 10 (1 for the Gaussian part
here: see "prior" below), lambda_motion 300,
lambda_scale 1000.  All of them,
the robust kernel and the length unit live in the frozen :class:`EnergyConfig`.

Convention
----------
``E = sum_t lambda_t |r_t|^2`` (no factor 1/2); every residual block below is returned
already multiplied by ``sqrt(lambda_t)``, so ``E_t = |r_t|^2`` and the total is
``|r|^2``.  The data term is ``lambda_data sum_n rho(|e_n|^2)`` (``lambda_data`` = 1 by default).

Units
-----
Unknowns are in metres and radians (as everywhere in the package).  Every *length
residual* is evaluated in CENTIMETRES (metres x ``length_unit`` = 100): the
supplement's sigma_x = 0.3 only makes sense in centimetres (3 mm, the noise scale of
a depth sensor at arm's length), and with lengths in cm the published weights keep
their relative meaning.  Normals and angles are unit-free / radians.  The motion term
mixes both: rotations in radians, the global translation in centimetres.

Unknowns (see :class:`State`)
-----------------------------
* ``core`` V_c (M, 3): the user's core control mesh in the rest pose (at the user's
  bone lengths and scale).
* ``kappa`` (2 + B,): global scale, bone-length scales and palm width.
* ``theta`` (F, P): pose per frame.
* ``inst`` V_f (F, M, 3): each frame's *rest-pose* instance mesh (paper: "instance
  meshes", related to the core by ARAP).  The posed instance surface of frame f is
  ``S(u; P(V_f; theta_f, kappa))``.  :attr:`ahs.fit.types.FitParams.instance` stores
  posed-space offsets ``P(V_f) - P(V_c)`` (so that posed instance = P(core) + offset,
  as :mod:`ahs.fit.result` writes it; LBS is affine per vertex, so the two are
  exactly interchangeable, see :func:`ahs.fit.correspondence.state_from_params`).
  Using V_f (not an offset) as the LM unknown makes the data rows independent of V_c
  (a linear change of variables; the undamped step is the same), which keeps J^T J
  sparse.
* ``face_idx, uv`` (N,), (N, 2): a continuous surface correspondence per data point
  (2 unknowns per point, updated by :func:`ahs.model.loop.walk`).

Terms (our interpretation of the paper, each with its residual)
-----------------------------------------------------------------
data       e_n = L (x_n - S(u_n; X_f)),  X_f = P(V_f; theta_f, kappa).  Robust kernel
           rho(s), s = |e|^2 in cm^2, width sigma_x, as a negative log-likelihood in
           units of sigma_x (x = s / sigma_x^2): Cauchy ``log(1 + x)`` (default),
           Geman-McClure ``x / (1 + x)`` or L2 ``x``.  Dividing by sigma_x^2 is our
           reading of "sigma_x": without it a 1 mm misfit of a point costs 0.01, and
           the supplement's prior weights (lambda_prior 10, lambda_motion 300) would
           bias every joint angle by several degrees at a few hundred points per
           frame; with it a point at 1 sigma costs 1 (Cauchy: log 2).  It enters LM
           as the *square-rooted* residual ``r_n = sqrt(lambda_data) g(s) e_n`` with
           ``g = sqrt(rho(s)/s)``, so ``|r_n|^2 = lambda_data rho(s)`` exactly, and its
           exact Jacobian ``(g I + 2 g'(s) e e^T) de`` (Triggs et al. 1999's
           correction to first order; Zach 2014, "Robust bundle adjustment
           revisited"): LM works on the true robust energy, no IRLS outer loop.
normals    sqrt(lambda_norm) (n_n - N(u_n; X_f)), N the unit normal ``S_u x S_v / |.|``;
           dN/du through the second derivatives S_uu, S_uv, S_vv, dN/dX through the
           basis derivatives.
m2d        sqrt(lambda_m2d / S) (pi(x_s) - q_s) for the S surface samples x_s (a face
           centre each, wrist faces left out) that project outside the observed mask,
           q_s the nearest mask pixel (pixels); not in the supplement (Tkach et al.
           2016's model-to-data term in 2D), lambda_m2d = 10 measured on the training
           subjects (:class:`EnergyConfig`).  The pose stage runs with and without it
           (``CorrespondenceConfig.pose_hypotheses``).
core       sqrt(lambda_core) L ARAP(V_c, T(kappa)) (:mod:`ahs.fit.arap`), with the
           reference T(kappa) = the template *retargeted* to kappa
           (:func:`ahs.model.kinematics.retarget`): the core is at the user's bone
           lengths, so comparing it with the template at the same bone lengths and
           scale penalises only non-skeletal shape change (bone lengths are the
           skeleton's job, and a scaled template is not a fair reference for a hand
           with longer fingers).  Rotations solved in closed form.
instance   sqrt(lambda_inst) L ARAP(V_f, V_c) per frame (rest pose, as in the paper;
           ARAP is invariant to the per-vertex rotations that posing applies, so
           this is the "instance against the posed core" up to the skinning's
           non-rigidity).
skeleton   sqrt(lambda_skeleton) L (J(kappa) - A V_c): the user's rest joints (heads
           of all bones and the fingertips) against a sparse regressor A with
           A @ template = template joints (:mod:`ahs.fit.joints`).
L2         sqrt(lambda_L2) L [(V_f - V_c) for every f; V_c - T(kappa)]: small
           instance offsets and small core deviation; fixes the gauge of ARAP.
           lambda_L2 is 200, not the supplement's 0.05 (a measured departure): ARAP
           cannot see a translation or a near-rigid turn of a finger, so at 0.05 the
           core drifted 5 mm (median; 30 mm at most) from the retargeted template and
           the instances re-posed digits (8-24 mm offsets), while the posed frames fitted
           the data.  Measured on the training subjects (template simulator subject 3,
           reference simulator subject 1; 10 frames, 400 points, SR300), rest-model
           error against the truth / best-scaled template: 0.05: 4.06 / 0.68 and 1.72 /
           0.99 mm; 5: 0.97, 0.85; 50: 0.57, 0.68; 200: 0.53, 0.65 mm; bone-length MAE
           1.87 -> 1.14 and 2.46 -> 1.75 mm.  Removing the instances (1.96-4.41 mm) or
           the motion term (3.88 mm) did not help: the core was what went wrong.  With
           lengths in centimetres and the data term in units of sigma_x (see above), the
           supplement's 0.05 was meant for another normalisation; the other weights keep
           the supplement's values but lambda_prior (below).
prior      [sqrt(lambda_prior) prior_residuals(theta_f); sqrt(lambda_limits)
           limit_residuals(theta_f)] (:mod:`ahs.model.pose_prior`), per frame.
           lambda_prior is 1, not the supplement's 10, and the limits keep 10 (a measured
           departure).  With the data term a negative log-likelihood in units of sigma_x
           (a point at 1 sigma costs about 1), lambda_prior = 1 makes the Gaussian prior
           (mean the rest pose, sd a quarter of each joint's range) a negative
           log-density on the same scale; at 10 it outweighed the data: started at the
           true shape and poses of a template-simulator subject, the fit moved the
           fingers towards the rest pose (prior energy 900 -> 1475 while the data term
           fell) and shortened the bones to make up for it.  Training subject 104
           (template simulator, 15 frames, 800 points, correspondence): posed surfaces
           1.14 -> 0.57 mm, bone-length MAE 1.02 -> 0.68 mm, rest model 0.44 -> 0.41 mm
           (0.3 gave the same; lambda_motion 30 instead of 300 changed little).  Over
           three training subjects (template simulator 104; reference simulator 101 and
           103, right hand, Kinect v2; 15 frames, 500 points, ``both``), mean rest model /
           bone MAE / posed surfaces: lambda_prior 1: 0.62 / 1.47 / 1.16 mm; 3: 0.61 /
           1.45 / 1.22 mm; 10: 0.69 / 1.81 / 1.54 mm.
motion     sqrt(lambda_motion) U (theta_f - theta_{f-1}) / g_f, f >= 1, U = 1 for angles
           and L for the translation (cm); g_f is the number of video frames between
           the two keyframes (from numeric frame stems, see
           :func:`ahs.fit.data.keyframe_gaps`).  The supplement's lambda_motion = 300
           is a per-video-frame smoothness weight; dividing by the gap keeps that
           meaning for sequences of sparse keyframes (the real SR305 sequence keeps
           every 20th frame) instead of pinning far-apart poses together.
scale      W (kappa - 1) (:func:`scale_prior_root`), a Gaussian prior about the
           template: by default the supplement's sqrt(lambda_scale) (kappa - 1), 1000
           for every entry (with the data in units of sigma_x a prior of sd 3.2 % per
           bone scale, independent).  Tried: the variation of adult hands that
           :mod:`ahs.model.subjects` documents (a digit-shared sd of 3 % and a per-bone
           sd of 2.5 %: lambda_scale = 1 / (0.03^2 + 0.025^2) = 656,
           ``scale_digit_share`` 0.59, the global scale at 1000).  Started at the truth
           of template-simulator training subject 101 on noise-free data, the
           supplement's prior shortened the ring and little fingers by 2.3 and 2.1 mm
           (their bones 5-7 % long; the silhouette and normal terms were not the cause).
           On the training subjects 100-105 (15 frames, 500 points, correspondence),
           supplement -> population prior: template simulator bone MAE 0.84 -> 0.70
           mm, rest 0.404 -> 0.407 mm, posed 0.76 -> 0.79 mm; reference bone MAE 1.70
           -> 1.70 mm, rest 0.78 -> 0.76 mm.  On the personalisation study's 12
           held-out subjects, against the same study with the supplement's prior (both
           run with the same code): template ``both`` bone MAE 0.63 -> 0.60 mm, 1 -> 2 of
           12 worse than the best-scaled template, correspondence 0.63 -> 0.59 mm, rest
           unchanged; reference ``both`` bone MAE 1.51 -> 1.54 mm (signed +0.13 ->
           +0.21), rest 0.60 -> 0.61 mm, correspondence 0 -> 1 of 12 worse than the
           best-scaled template.  The independent simulator, the one that stands
           for real hands, did not gain, so the supplement's prior stays.  Looser (300,
           share 0.59, training): template bone MAE 0.65 mm but rest 0.43 mm and posed
           0.82 mm; reference 1.64 / 0.74 mm.
           Phalanges are seen only through how a finger bends, and the prior shrinks
           them towards the template's proportions (reference subject 101 with only its
           bone scales changed, 15 frames: the little finger's middle phalanx fitted
           at 1.01 for a true 0.86; the same subject at the template's shape has every
           digit within 0.4 mm).  Tried: lambda_scale 200 with the global scale free
           (lambda_global_scale 1): three training subjects, mean rest model / bone
           MAE 0.58 / 1.36 mm against 0.62 / 1.47 mm, most of it from one subject; on
           the held-out subjects where the study had run (14 of its 48 fits) it was
           worse (template-simulator bone MAE 0.40 -> 0.62, 0.58 -> 0.84, 0.64 -> 0.94
           mm; reference rest 0.68 -> 0.96 mm on one), so it is not the default.
           lambda_scale 100 gave no more on the training subjects.
           Re-measured with this code on the training subjects 100-105 (correspondence
           fits, 15 frames, 500 points), lambda_scale 1000 -> 200 alone: reference
           bone MAE 1.70 -> 1.47 mm, rest 0.78 -> 0.72 mm, but the little finger +3.2
           -> +3.9 mm; template bone MAE 0.84 -> 0.79 mm, rest 0.404 -> 0.443 mm, posed
           0.76 -> 0.82 mm; at 50 a reference little finger came out 13 mm long and
           the template bone MAE rose to 1.05-1.17 mm (two and three subjects).  The
           phalanges are where the data say least: over the reference simulator's
           subjects a phalanx keeps 12 % (correspondence) to 21 % (``both``) of its
           drawn departure from the template's proportions (the metacarpals far more;
           ``metrics.gt.proportions_recovered`` measures it per fit), and neither a
           wider kernel (``sigma_x`` 0.6: bone MAE 1.88 mm) nor a calibration motion
           with deeper flexion (finger levels 0.6-0.8 instead of 0.25-0.5; four
           subjects: bone MAE 1.72 mm, posed surfaces 2.04 mm, the same 12 %) gave
           them back.
           On the reference simulator a fitted bone keeps about two thirds of its
           departure from the template's proportions: over the 12 held-out ``both``
           fits of the uncertainty study, relative error = -0.68 (s_b - 1), r = -0.82,
           s_b the subject's drawn bone scale (metacarpals -0.35, phalanges -0.75 to
           -0.8); the template and the reference hand have the same bone lengths at
           unit factors, so it is the fit.  Not the cause, each measured on the
           training subjects 100-105 (correspondence fits; reference bone MAE 1.70 mm
           and the slope -0.71 in every case): a digit-shared prior
           (``scale_digit_share`` 0.59: 1.74 mm), lambda_skeleton 5 and 50 (1.71, 1.73
           mm; 0.05 and 0.005 gave 1.703 mm, the same as 0.5 to the micrometre: below
           the supplement's weight the skeleton term decides nothing), no stopping rule (the shape stage ran 23-43 iterations, not 15: 1.70
           mm), no instance meshes (1.70 mm), a lighter core L2 (``lambda_core_l2`` 50
           and 20: 1.75, 1.79 mm).
           The signed bias (fitted bones +0.75 mm on average there) follows the
           subject's palm width ``p``: the global scale's relative error is 0.26 (p - 1)
           (r = 0.90 over the 12 held-out reference fits; 0.44-0.48, r = 0.83-0.91, on
           the template simulator, whose palm width is :mod:`ahs.model.shape`'s own),
           so a wide palm makes the whole hand, and every bone, longer.  Reference
           subject 101 (p = 1.11) re-simulated with p = 1: global scale error +4.1 ->
           +0.6 %, signed bone error +2.18 -> +1.21 mm; with the template's
           proportions (only its global scale kept): +0.3 mm.  The core could take the
           width on, and does not: with the palm-width and digit-thickness modes of
           :func:`ahs.model.shape.apply_shape` minimised out of the core's L2 reference,
           and of its ARAP reference too, the fitted core kept the template's width
           (mode amplitude -0.004 against the true -0.06 on template subject 104, whose
           error stayed -0.81 mm).  What the core cannot carry is the skeleton: the
           joints are a function of ``kappa`` alone, so a narrower core palm leaves the
           fingers turning about the template's knuckles, which the bent frames see.
           So the palm width is in the kinematic shape (``kappa[-1]``, joints
           moving with it as :func:`ahs.model.shape.apply_shape` moves them, see
           :mod:`ahs.model.kinematics`), with its own prior weight
           (``lambda_palm_width``; held at 1 by default, see there).  Measured on the
           training subjects 100-105 (15 frames, 500 points, correspondence fits),
           held at 1 (weight 1e8) against free (500; 150 gave the same to 0.01 mm): template simulator rest model
           0.405 -> 0.331 mm (subject 100, p = 1.062: 0.49 -> 0.23 mm, fitted w 1.065;
           104, p = 0.940: 0.45 -> 0.36 mm, w 0.955), bone MAE 0.84 -> 0.84 mm, posed
           0.76 -> 0.73 mm; reference simulator rest 0.78 -> 0.79 mm, bone MAE 1.70 ->
           1.75 mm, signed +0.75 -> +0.88 mm.  The reference simulator's palm width
           widens the palm's flesh about each metacarpal and hardly spreads the
           knuckles (:func:`ahs.sensor.reference_sim.shape_rest`), so its ``w`` is not
           this one (fitted 0.95-1.03 for true 0.96-1.15), and what lengthens its bones
           is still open.

Every term is a pure function: the priors (prior, motion, scale, skeleton, L2) of
:mod:`ahs.fit.priors` over their own unknowns, the ARAP residuals of :mod:`ahs.fit.arap`,
and the data, normal and model-to-data terms of :mod:`ahs.fit.data_terms` over the posed
surface they see (their derivatives with respect to each point's support of posed
control vertices and its patch coordinates).  :class:`Problem` poses each frame, chains
the data terms' derivatives through the skinning (:meth:`Problem._surface_columns`) and
assembles every term into one sparse J (:meth:`Problem._place` puts a prior's blocks in
its columns).  Each term's derivatives are checked against central differences in
tests/fit/test_priors.py and tests/fit/test_data_terms.py, the assembled J in
tests/fit/test_energy.py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from ahs.fit import arap
from ahs.fit.data_terms import Silhouettes, data_term, model_to_data_term, normal_term, sample_surface
from ahs.fit.joints import JointRegressor, build_regressor, rest_joints
from ahs.fit.priors import core_l2_term, instance_l2_term, motion_term, pose_prior_term, scale_term, skeleton_term
from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model import loop_tables as tab
from ahs.model.shape import digit_of_bone

if TYPE_CHECKING:
    from ahs.fit.lm import BlockPreconditioner

__all__ = [
    "EnergyConfig",
    "TERMS",
    "EnergyModel",
    "SurfaceBasis",
    "surface_basis",
    "State",
    "Layout",
    "Problem",
    "posed_instance",
    "BLOCKS",
    "scale_prior_root",
]

#: Names of the terms, in the order of the rows of J.
TERMS = ("data", "normals", "m2d", "core", "instance", "skeleton", "l2", "prior", "motion", "scale")
#: Unknown blocks, in the order of the columns of J (correspondences last, for the Schur complement).
BLOCKS = ("core", "kappa", "theta", "inst", "corr")


@dataclass(frozen=True)
class EnergyConfig:
    """Weights and kernel of the energy (defaults: the supplement, sec. 2).

    Attributes:
        sigma_x: robust kernel width, centimetres.
        kernel: "cauchy", "geman_mcclure" or "l2".
        lambda_data: weight of the data term (the paper's is 1).
        lambda_norm .. lambda_scale: the supplement's weights.
        lambda_limits: weight of the joint-limit residuals; None = lambda_prior (the
            supplement has one weight for both: its 10 is kept for the limits).
        lambda_core_l2: weight of the core's deviation from the retargeted template
            ``V_c - T(kappa)`` in the L2 term; None = lambda_l2 (the supplement has one
            lambda_L2 for both).
        lambda_m2d: weight of the model-to-data silhouette term (not in the supplement;
            Tkach et al. 2016's E_m2d in 2D): per frame, ``lambda_m2d`` times the mean
            squared pixel distance of the model's surface samples that project outside
            the observed hand mask to that mask.  10, a measured addition to the
            paper's energy (0 turns it off).  Without it nothing stops a finger from
            lying where the depth shows none: in the reference simulator's side views
            37-56 ring-finger points per frame had the little finger as their
            correspondence, and subject 105's little finger came out +11.3 mm long.
            Measured at 10 (15 frames, 500 points, ``both``) with the pose stage run
            with and without the term (``CorrespondenceConfig.pose_hypotheses``), on
            the training subjects, against the term off: reference simulator
            (100-105, motion 7, 0.7 m) rest model 0.62 / 0.93 / 0.94 / 0.78 / 0.77 /
            0.98 -> 0.76 / 0.90 / 0.93 / 0.60 / 0.70 / 0.58 mm (mean 0.83 -> 0.75),
            bone MAE 1.71 -> 1.55 mm, posed surfaces 1.73 -> 1.47 mm, little finger
            +11.3 -> +4.5 mm on 105; template simulator (100, 104, t104) rest 0.47 /
            0.47 / 0.45 -> 0.45 / 0.46 / 0.45 mm, posed 0.46 / 1.03 / 0.57 -> 0.43 /
            1.17 / 0.68 mm.  With the term in the pose stage
            alone (no second hypothesis) the template-simulator poses suffered
            (posed 0.46 -> 1.20 mm on subject 100, a fist frame 5 mm off); 100 was no
            better than 10; a Cauchy kernel of 5 px on the pixel distance
            (``m2d_sigma_px``) kept less of the reference gain.
        m2d_dilate_px: the mask is dilated by this many pixels first (segmentation
            and the model's silhouette disagree by a pixel or two at best).
        m2d_sigma_px: width (pixels) of a Cauchy kernel on each sample's pixel
            distance ``d``: the sample costs ``sigma^2 log(1 + d^2 / sigma^2)``
            instead of ``d^2`` (the same for ``d << sigma``), so that a finger far
            outside the mask, whose nearest mask pixel says nothing about where it
            belongs, pulls no harder than one a few pixels out.  0: no kernel.
        m2d_occupied_m: a sample outside the mask is left alone where the sensor saw
            a surface at its pixel less than this far behind it (metres), or in front
            of it: that pixel is not free space but something that is not the hand
            (the forearm beyond the segmenter's wrist cut, a sleeve, an occluder), so
            it says nothing against the model being there.  Only pixels with no
            measurement or with a surface further back count against it.  On six
            training sequences the true hand has 1.2-4.6 % of its pixels outside the
            dilated mask, mostly the band of wrist below the segmenter's cut; with
            this rule (0.02 m) 0.1-0.2 %.  0: the mask alone.
        lambda_global_scale: weight of ``(kappa_0 - 1)^2``, the global scale's pull to
            the template's size; None = lambda_scale (the supplement has one weight for
            every entry of kappa).  Measured on the training subjects: 100 for the
            global scale with 5000 for the bone scales gave rest errors 0.56 / 0.83 mm
            against 0.53 / 0.65 mm with the supplement's single weight, so it stays None.
        lambda_palm_width: weight of ``(w - 1)^2``, the palm width's pull to the
            template's (``w`` = ``kappa[-1]``, :mod:`ahs.model.kinematics`; not in the
            supplement, whose skeleton cannot widen); None = lambda_scale.  1e6 (sd
            0.1 %) holds it at the template's: the supplement's model, the default,
            because freeing it did not pay on held-out subjects.  500 frees it (a
            Gaussian prior of sd 4.5 %, the spread of adult hand breadth over hand
            length, :mod:`ahs.model.subjects`).  Measured with 500 against held at 1,
            training subjects 100-105 (correspondence fits; see "scale" in the module
            docstring): template simulator rest model 0.405 -> 0.331 mm, reference
            bone MAE 1.70 -> 1.75 mm.  The personalisation study's 12 held-out
            subjects (15 frames, 500 points), held at 1 -> 500, the same code
            otherwise: template simulator, ``both``: rest 0.34 -> 0.31 mm but 1 -> 3 of
            12 subjects worse than the best-scaled template, bone MAE 0.63 -> 0.64 mm;
            correspondence: rest 0.41 -> 0.34 mm; reference simulator, ``both``: rest
            0.60 -> 0.64 mm, bone MAE 1.51 (+0.13) -> 1.52 (+0.32) mm; correspondence:
            rest 0.70 -> 0.74 mm, bone 1.61 -> 1.65 mm.
        scale_digit_share: ``rho`` in [0, 1): the share of each phalanx's prior variance
            that the bones of one digit have in common (:func:`scale_prior_root`).  0 is
            the supplement's independent prior on every bone scale.  Hands vary more in
            how long a whole digit is than in how its length splits between the
            phalanges (the template simulator's anthropometric subjects: a digit-shared
            sd of 3 % and a per-bone sd of 2.5 %, ``rho`` = 0.59); with ``rho`` > 0 the
            prior lets a digit's length follow the data while still holding its
            phalanges' proportions, which only the finger's bending shows.  An option,
            not the default (with lambda_scale 656 too, see "scale" in the module
            docstring): measured on the training subjects (seeds 100-105, 15 frames,
            500 points, correspondence fits) at 0.59 against 0, template simulator: rest
            model 0.405 -> 0.397 mm, bone MAE 0.84 -> 0.74 mm, 4 -> 3 of 6 worse than the
            best-scaled template; reference simulator: rest 0.783 -> 0.777 mm, bone MAE
            1.70 -> 1.74 mm, the little finger +3.2 -> +3.5 mm.  The reference subjects'
            bone errors follow their bone-scale draws ``s_b`` (relative error
            -0.71 (s_b - 1), r = -0.8) equally with either prior: what holds a bone near
            the template's proportions there is not this prior's independence.
        length_unit: residual length units per metre (100: centimetres).
    """

    sigma_x: float = 0.3
    kernel: str = "cauchy"
    lambda_data: float = 1.0
    lambda_norm: float = 0.1
    lambda_core: float = 3.0
    lambda_inst: float = 2.5
    lambda_skeleton: float = 0.5
    lambda_l2: float = 200.0
    lambda_prior: float = 1.0
    lambda_limits: float | None = 10.0
    lambda_core_l2: float | None = None
    lambda_m2d: float = 10.0
    m2d_dilate_px: int = 2
    m2d_sigma_px: float = 0.0
    m2d_occupied_m: float = 0.02
    lambda_global_scale: float | None = None
    lambda_palm_width: float | None = 1e6
    lambda_motion: float = 300.0
    lambda_scale: float = 1000.0
    scale_digit_share: float = 0.0
    length_unit: float = 100.0

    def __post_init__(self) -> None:
        if self.kernel not in ("cauchy", "geman_mcclure", "l2"):
            raise ValueError(f"kernel must be 'cauchy', 'geman_mcclure' or 'l2', got {self.kernel!r}")
        if not self.sigma_x > 0 or not self.length_unit > 0:
            raise ValueError("sigma_x and length_unit must be positive")
        if not self.m2d_sigma_px >= 0:
            raise ValueError(f"m2d_sigma_px must be >= 0, got {self.m2d_sigma_px}")
        if not self.m2d_occupied_m >= 0:
            raise ValueError(f"m2d_occupied_m must be >= 0, got {self.m2d_occupied_m}")
        if not 0.0 <= self.scale_digit_share < 1.0:
            raise ValueError(f"scale_digit_share must be in [0, 1), got {self.scale_digit_share}")
        for f in dataclasses.fields(self):
            if f.name.startswith("lambda_"):
                v = getattr(self, f.name)
                if v is not None and not v >= 0:
                    raise ValueError(f"{f.name} must be >= 0, got {v}")

    @property
    def limits_weight(self) -> float:
        return self.lambda_prior if self.lambda_limits is None else self.lambda_limits

    @property
    def global_scale_weight(self) -> float:
        return self.lambda_scale if self.lambda_global_scale is None else self.lambda_global_scale

    @property
    def core_l2_weight(self) -> float:
        return self.lambda_l2 if self.lambda_core_l2 is None else self.lambda_core_l2


# --------------------------------------------------------------------------- #
# Robust kernel
# --------------------------------------------------------------------------- #


# --------------------------------------------------------------------------- #
# Model-side precomputation and surface evaluation
# --------------------------------------------------------------------------- #

_SECOND = {"uu": tab.D_U @ tab.D_U, "uv": tab.D_U @ tab.D_V, "vv": tab.D_V @ tab.D_V}


def scale_prior_root(bone_digit: np.ndarray, lambda_scale: float, lambda_global: float,
                     digit_share: float = 0.0, lambda_width: float | None = None) -> np.ndarray:
    """The square root ``W`` (S, S), S = 2 + B, of the scale term's information matrix.

    The scale term is ``W (kappa - 1)``, so its energy is ``(kappa - 1)^T W^T W (kappa - 1)``,
    a Gaussian prior on ``kappa`` of mean 1 (the template) and covariance
    ``(W^T W)^-1``: the global scale ``kappa_0`` with variance ``1 / lambda_global``, and
    the bone scales with variance ``sigma^2 = 1 / lambda_scale`` each.  Bones of one digit
    (``bone_digit`` >= 0 the same) have covariance ``digit_share * sigma^2`` with each
    other; the wrist and the metacarpals (``bone_digit`` -1) are independent; the palm
    width ``kappa_{B+1}`` has variance ``1 / lambda_width``.  With ``digit_share`` 0 and
    ``lambda_width`` None this is the supplement's ``sqrt(lambda_scale) (kappa - 1)`` for
    every entry (Taylor et al. 2014 supplement, sec. 2), exactly.

    Args:
        bone_digit: (B,) digit of each bone, -1 for none.
        lambda_scale, lambda_global: the weights (0 gives a zero row: no prior there).
        digit_share: ``rho`` in [0, 1).
        lambda_width: the palm width's weight; None = ``lambda_scale``.

    Returns:
        (S, S): diagonal but for one upper-triangular block per digit (the transposed
        Cholesky factor of that block's information matrix); row and column 0 are the
        global scale, the last the palm width.
    """
    d = np.asarray(bone_digit, dtype=np.int64)
    S = 2 + len(d)
    W = np.zeros((S, S))
    W[0, 0] = np.sqrt(lambda_global)
    idx = np.arange(1, S - 1)
    W[idx, idx] = np.sqrt(lambda_scale)
    W[S - 1, S - 1] = np.sqrt(lambda_scale if lambda_width is None else lambda_width)
    if digit_share > 0 and lambda_scale > 0:
        for g in np.unique(d[d >= 0]):
            cols = 1 + np.flatnonzero(d == g)
            k = len(cols)
            cov = ((1.0 - digit_share) * np.eye(k) + digit_share * np.ones((k, k))) / lambda_scale
            W[np.ix_(cols, cols)] = np.linalg.cholesky(np.linalg.inv(cov)).T  # W_g^T W_g = cov^-1
    return W


@dataclass(frozen=True, eq=False)
class EnergyModel:
    """Everything of the hand model the energy needs, computed once.

    Attributes:
        patches: Loop patches; skeleton, weights (M, B), template (M, 3) metres.
        limits: pose limits and prior.
        support: (F, K) int64 control vertices of each patch (padded with distinct other vertices).
        coef: (F, 15, K) monomial coefficients of each patch on its support (0 on pads).
        spokes: ARAP spokes of the control mesh.
        regressor: the joint regressor.
        m2d_cols, m2d_w: (S, K) support and basis weights of the model-to-data term's
            surface samples: the centre of every control face outside the wrist (faces
            whose vertices belong mostly to the root bone are left out: where the
            forearm is cut off, a model and a segmentation disagree by construction).
    """

    patches: loop.Patches
    skeleton: kin.Skeleton
    weights: np.ndarray
    template: np.ndarray
    limits: Any
    support: np.ndarray
    coef: np.ndarray
    spokes: arap.Spokes
    regressor: JointRegressor
    m2d_cols: np.ndarray | None = None
    m2d_w: np.ndarray | None = None
    bone_digit: np.ndarray | None = None  # (B,) digit 0..4 of each bone, -1 for wrist and metacarpals

    @property
    def n_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def n_pose(self) -> int:
        return kin.n_pose(self.skeleton.n_bones)

    @property
    def n_shape(self) -> int:
        return kin.n_shape(self.skeleton.n_bones)

    @staticmethod
    def from_hand(model: Any) -> "EnergyModel":
        """Build from a :class:`ahs.model.hand.HandModel`."""
        return _energy_model(model)


_EM_CACHE: dict[int, tuple[Any, EnergyModel]] = {}


def _energy_model(model: Any) -> EnergyModel:
    key = id(model)
    hit = _EM_CACHE.get(key)
    if hit is not None and hit[0] is model:
        return hit[1]
    P = model.patches
    mm = P.monomial_matrix.tocsr()
    F = P.n_faces
    sup = []
    for f in range(F):
        blk = mm[15 * f : 15 * f + 15]
        sup.append(np.unique(blk.indices))
    K = max(len(s) for s in sup)
    support = np.zeros((F, K), dtype=np.int64)
    coef = np.zeros((F, 15, K))
    M = P.n_vertices
    for f, s in enumerate(sup):
        support[f, : len(s)] = s
        # Pad with distinct unused vertices (zero weight) so that rows of J have distinct columns.
        support[f, len(s) :] = np.setdiff1d(np.arange(min(M, 2 * K + 1)), s)[: K - len(s)]
        coef[f, :, : len(s)] = mm[15 * f : 15 * f + 15][:, s].toarray()
    t = model.template
    Wt = np.asarray(t.weights, dtype=np.float64)
    faces = np.asarray(t.faces, dtype=np.int64)
    keep = np.flatnonzero(Wt[faces, 0].mean(axis=1) < 0.5)
    centre = np.full((len(keep), 2), 1.0 / 3.0)
    mono = tab.monomials_with_derivatives(centre)[:, 0]  # (S, 15)
    m2d_w = np.einsum("nm,nmk->nk", mono, coef[keep])
    em = EnergyModel(
        patches=P,
        skeleton=model.skeleton,
        weights=np.asarray(t.weights, dtype=np.float64),
        template=np.asarray(t.vertices, dtype=np.float64),
        limits=model.limits,
        support=support,
        coef=coef,
        spokes=arap.spokes_from_faces(t.faces, len(t.vertices)),
        regressor=build_regressor(t.vertices, model.skeleton),
        m2d_cols=support[keep],
        m2d_w=m2d_w,
        bone_digit=digit_of_bone(t.bone_names),
    )
    _EM_CACHE[key] = (model, em)
    return em


@dataclass(frozen=True)
class SurfaceBasis:
    """Basis weights of N surface points on their patches' supports.

    Attributes:
        cols: (N, K) control vertex of each weight.
        w, wu, wv, wuu, wuv, wvv: (N, K) weights of S, S_u, S_v, S_uu, S_uv, S_vv.
    """

    cols: np.ndarray
    w: np.ndarray
    wu: np.ndarray
    wv: np.ndarray
    wuu: np.ndarray | None = None
    wuv: np.ndarray | None = None
    wvv: np.ndarray | None = None

    def apply(self, which: str, X: np.ndarray) -> np.ndarray:
        """``sum_k weight_k X[cols_k]``: (N, D) for X (M, D)."""
        return np.einsum("nk,nkd->nd", getattr(self, which), X[self.cols])


def surface_basis(em: EnergyModel, face_idx: np.ndarray, uv: np.ndarray, second: bool = True) -> SurfaceBasis:
    """Basis weights of the limit surface at (face_idx (N,), uv (N, 2)).

    Identical to :func:`ahs.model.loop.basis_matrix` (positions, 'u', 'v', 'uu',
    'uv', 'vv'), restricted to each patch's support.
    """
    fi = np.asarray(face_idx, dtype=np.int64)
    uv = np.asarray(uv, dtype=np.float64)
    C = em.coef[fi]  # (N, 15, K)
    mono = tab.monomials_with_derivatives(uv)  # (N, 3, 15)
    w3 = np.einsum("nam,nmk->nak", mono, C)
    out = dict(cols=em.support[fi], w=w3[:, 0], wu=w3[:, 1], wv=w3[:, 2])
    if second:
        m0 = tab.monomials(uv)
        for k, D in _SECOND.items():
            out["w" + k] = np.einsum("nm,nmk->nk", m0 @ D.T, C)
    return SurfaceBasis(**out)


def posed_instance(model: Any, core: np.ndarray, kappa: np.ndarray, theta: np.ndarray,
                   offset: np.ndarray | None = None) -> np.ndarray:
    """The posed instance control mesh ``P(V_c; theta_f, kappa) + D_f`` (M, 3), metres.

    ``offset`` is :attr:`FitParams.instance` [f] (posed-space offsets, zeros if None).
    """
    X = kin.pose_vertices(model.skeleton, model.template.weights, np.asarray(core, float), theta, kappa).points
    return X if offset is None else X + offset


# --------------------------------------------------------------------------- #
# State and layout
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class State:
    """All unknowns of the lifted problem.

    Attributes:
        core: (M, 3) rest core mesh, metres.
        kappa: (S,) shape.
        theta: (F, P) poses.
        inst: (F, M, 3) rest-pose instance meshes V_f (absolute), metres, or None when
            instances are not used (then V_f = V_c).
        face_idx: (N,) int64, uv: (N, 2) correspondences of all points (frames concatenated).
    """

    core: np.ndarray
    kappa: np.ndarray
    theta: np.ndarray
    inst: np.ndarray | None
    face_idx: np.ndarray
    uv: np.ndarray

    def instance_mesh(self, f: int) -> np.ndarray:
        return self.core if self.inst is None else self.inst[f]

    def replace(self, **kw: Any) -> "State":
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class Layout:
    """Which unknown blocks are active and where their columns are.

    Attributes:
        active: the active block names, a subset of :data:`BLOCKS` in that order.
        sizes: block name -> number of columns; offsets: block name -> first column.
        per_frame: block name -> columns per frame (theta, inst) or 0.
    """

    active: tuple[str, ...]
    sizes: dict[str, int]
    offsets: dict[str, int]
    per_frame: dict[str, int]

    @property
    def n(self) -> int:
        return sum(self.sizes[b] for b in self.active)

    @property
    def n_point_blocks(self) -> int:
        """Correspondence blocks of 2 columns at the end of J (0 if inactive)."""
        return self.sizes["corr"] // 2 if "corr" in self.active else 0

    @staticmethod
    def build(active: tuple[str, ...] | list[str], M: int, S: int, F: int, P: int, N: int,
              use_instances: bool) -> "Layout":
        act = tuple(b for b in BLOCKS if b in set(active) and (b != "inst" or use_instances))
        unknown = set(active) - set(BLOCKS)
        if unknown:
            raise ValueError(f"unknown unknown-blocks {sorted(unknown)}; use {BLOCKS}")
        per = {"core": 0, "kappa": 0, "theta": P, "inst": 3 * M, "corr": 0}
        sizes = {"core": 3 * M, "kappa": S, "theta": F * P, "inst": F * 3 * M, "corr": 2 * N}
        offsets, o = {}, 0
        for b in act:
            offsets[b] = o
            o += sizes[b]
        return Layout(act, sizes, offsets, per)


# --------------------------------------------------------------------------- #
# Term assembly
# --------------------------------------------------------------------------- #


@dataclass
class _Coo:
    """COO pieces of one term: residual rows local to the term, columns global."""

    rows: list = field(default_factory=list)
    cols: list = field(default_factory=list)
    vals: list = field(default_factory=list)

    def add(self, rows, cols, vals) -> None:
        rows, cols, vals = np.broadcast_arrays(rows, cols, vals)
        self.rows.append(rows.ravel())
        self.cols.append(cols.ravel())
        self.vals.append(vals.ravel())


class Problem:
    """The lifted problem on one data set: residuals, Jacobian, energy, retraction.

    Args:
        model: a HandModel.
        points: (N, 3) data points (metres), frames concatenated; normals: (N, 3).
        point_frame: (N,) int64 frame of each point (non-decreasing).
        n_frames: F.
        config: the energy.
        active: the unknown blocks LM may change (subset of :data:`BLOCKS`).
        use_instances: whether per-frame instance meshes exist.
        frame_gaps: (F - 1,) video frames between consecutive keyframes (motion term).
        silhouettes: the observed masks (model-to-data term), or None.
        max_uv_step: LM's trust region on each correspondence step (:meth:`clip_step`).

    A :class:`ahs.fit.lm.LeastSquaresProblem`: :func:`ahs.fit.lm.minimise` reads its
    :attr:`point_blocks`, :meth:`precond_blocks` and :meth:`clip_step`.
    """

    def __init__(self, model: Any, points: np.ndarray, normals: np.ndarray, point_frame: np.ndarray,
                 n_frames: int, config: EnergyConfig, active=BLOCKS, use_instances: bool = True,
                 frame_gaps: np.ndarray | None = None, silhouettes: Silhouettes | None = None,
                 max_uv_step: float = float("inf")):
        self.model = model
        self.em = _energy_model(model)
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        self.point_frame = np.asarray(point_frame, dtype=np.int64)
        if np.any(np.diff(self.point_frame) < 0):
            raise ValueError("points must be grouped by frame in frame order")
        self.F = int(n_frames)
        self.cfg = config
        self.use_instances = bool(use_instances)
        em = self.em
        self.M, self.S, self.P, self.N = em.n_vertices, em.n_shape, em.n_pose, len(self.points)
        digits = em.bone_digit if em.bone_digit is not None else np.full(self.S - 2, -1)
        self.scale_root = scale_prior_root(digits, config.lambda_scale, config.global_scale_weight,
                                           config.scale_digit_share, config.lambda_palm_width)
        self.layout = Layout.build(active, self.M, self.S, self.F, self.P, self.N, self.use_instances)
        self.frame_slices = [np.flatnonzero(self.point_frame == f) for f in range(self.F)]
        U = np.ones(self.P)
        U[3:6] = config.length_unit
        self.motion_units = U
        gaps = np.ones(max(self.F - 1, 0)) if frame_gaps is None else np.asarray(frame_gaps, dtype=np.float64)
        if gaps.shape != (max(self.F - 1, 0),) or np.any(gaps <= 0):
            raise ValueError(f"frame_gaps must be {max(self.F - 1, 0)} positive numbers")
        self.frame_gaps = gaps
        if silhouettes is not None and len(silhouettes.inside) != self.F:
            raise ValueError(f"{len(silhouettes.inside)} silhouettes for {self.F} frames")
        self.silhouettes = silhouettes if config.lambda_m2d > 0 else None
        self.max_uv_step = float(max_uv_step)
        self._column_map: sp.csr_matrix | None = None  # built on first use (column_map)
        self._shape_cache: tuple | None = None  # (core, kappa, inst, residuals, rotations), see _shape_terms
        self._gram_pattern: tuple | None = None  # see _instance_gram

    @classmethod
    def priors_only(cls, model: Any, n_frames: int, config: EnergyConfig, active=BLOCKS,
                    frame_gaps: np.ndarray | None = None) -> "Problem":
        """The priors of the energy alone, over (core, kappa, theta) of ``n_frames``
        frames: core ARAP, skeleton, core L2, pose prior and limits, motion, scale (the
        pure terms of :mod:`ahs.fit.priors` and :mod:`ahs.fit.arap`), no data and no
        instance meshes.  The render refinement stacks its own data rows on these
        (:class:`ahs.fit.render_energy.RenderProblem`), so both fitters share one
        implementation of every prior."""
        return cls(model, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), n_frames, config,
                   active=tuple(active), use_instances=False, frame_gaps=frame_gaps)

    # -- columns ------------------------------------------------------------ #

    def _col(self, block: str, local: np.ndarray, frame: int = 0) -> np.ndarray | None:
        lay = self.layout
        if block not in lay.offsets:
            return None
        return lay.offsets[block] + frame * lay.per_frame[block] + np.asarray(local)

    def _vcols(self, f: int, local: np.ndarray) -> np.ndarray | None:
        """Columns of the rest mesh frame f's surface depends on (V_f, or V_c)."""
        return self._col("inst", local, f) if self.use_instances else self._col("core", local)

    # -- evaluation ---------------------------------------------------------- #

    def evaluate(self, state: State, jacobian: bool = True, rotations: dict | None = None):
        """Residuals (and Jacobian) of every term.

        Args:
            state: the unknowns.
            jacobian: also assemble J.
            rotations: ARAP rotations to hold fixed ({"core": (M,3,3), "inst": (F,M,3,3)});
                by default solved in closed form (for tests of J against differences).

        Returns:
            dict with "r" (R,), "terms" (name -> energy), "term_rows" (name -> slice),
            "rotations", and if jacobian "J" (csr (R, n)) and "point_rows" (N, k) int64:
            the rows of J in which each point's correspondence appears; with instance
            meshes among the unknowns also "known_gram": (rows, G), the instance term's
            rows and their Gram matrix G = J[rows]^T J[rows] (csr (n, n)), formed from
            the ARAP blocks (:func:`ahs.fit.arap.arap_gram_blocks`) for LM's normal
            equations (:func:`ahs.fit.lm.solve_damped`).
        """
        cfg, em = self.cfg, self.em
        N = self.N
        rs: dict[str, np.ndarray] = {}
        coos: dict[str, _Coo] = {t: _Coo() for t in TERMS}
        basis = surface_basis(em, state.face_idx, state.uv, second=cfg.lambda_norm > 0)
        data_r = np.zeros((N, 3))
        norm_r = np.zeros((N, 3))
        rot_out: dict[str, Any] = {}
        e3 = np.arange(3)
        pt_cols: list[np.ndarray] = []
        pt_vals: list[np.ndarray] = []
        sil = self.silhouettes
        n_s = 0 if sil is None else len(em.m2d_w)
        m2d_r = np.zeros((self.F, n_s, 2))
        m2d_rows: list[np.ndarray] = []
        m2d_cols: list[np.ndarray] = []
        m2d_vals: list[np.ndarray] = []
        frames = [f for f in range(self.F)
                  if len(self.frame_slices[f]) or (sil is not None and bool(sil.usable[f]))]

        results = [self._frame_terms(f, state, basis, jacobian) for f in frames]
        for res in results:
            f, idx = res["frame"], res["idx"]
            if res["m2d_r"] is not None:
                m2d_r[f] = res["m2d_r"]
                m2d_rows.extend(res["m2d"][0])
                m2d_cols.extend(res["m2d"][1])
                m2d_vals.extend(res["m2d"][2])
            if res["data"] is None:
                continue
            data_r[idx] = res["data"]
            if res["normals"] is not None:
                norm_r[idx] = res["normals"]
            if res["cols"] is not None:
                pt_cols.append(res["cols"])
                pt_vals.append(res["vals"])
        rs["data"] = data_r.ravel()
        rs["normals"] = norm_r.ravel() if cfg.lambda_norm > 0 else np.zeros(0)
        rs["m2d"] = m2d_r.ravel()
        if m2d_rows:
            coos["m2d"].add(np.concatenate(m2d_rows), np.concatenate(m2d_cols), np.concatenate(m2d_vals))

        grams: dict[str, sp.csr_matrix] = {}
        self._shape_terms(state, jacobian, rotations, rs, coos, rot_out, grams)

        # The priors (ahs.fit.priors): pure terms over theta (frame-major) and kappa.
        th_cols = self._col("theta", np.arange(self.F * self.P))
        k_cols = self._col("kappa", np.arange(self.S))
        for name, (r, Jt), cols in (
            ("prior", pose_prior_term(em.limits, state.theta, cfg.lambda_prior, cfg.limits_weight), th_cols),
            ("motion", motion_term(state.theta, self.motion_units, self.frame_gaps, cfg.lambda_motion), th_cols),
            ("scale", scale_term(state.kappa, self.scale_root), k_cols),
        ):
            rs[name] = r
            if jacobian and cols is not None and Jt.nnz:
                Jt = Jt.tocoo()
                coos[name].add(Jt.row, cols[Jt.col], Jt.data)

        # Stack.
        term_rows, o = {}, 0
        for t in TERMS:
            term_rows[t] = slice(o, o + len(rs[t]))
            o += len(rs[t])
        r_all = np.concatenate([rs[t] for t in TERMS])
        terms = {t: float(rs[t] @ rs[t]) for t in TERMS}
        out = {"r": r_all, "terms": terms, "term_rows": term_rows, "rotations": rot_out,
               "energy": float(r_all @ r_all)}
        if jacobian:
            nc = self.layout.n
            blocks = []
            for t in TERMS:
                nr = len(rs[t])
                if t in ("data", "normals") and nr:
                    sl = slice(0, 3) if t == "data" else slice(3, 6)
                    if pt_cols:
                        cc = np.concatenate(pt_cols)  # (N, W), points in order
                        vv = np.concatenate([v[:, sl] for v in pt_vals])  # (N, 3, W)
                        # The supports are padded to one width with zero weights: 46 % of
                        # the entries of a shape-stage J were exact zeros, which every
                        # later product (the Schur complement, J^T J, J^T r) paid for.
                        keep = vv.ravel() != 0.0
                        ip = np.zeros(nr + 1, dtype=np.int64)
                        np.cumsum(keep.reshape(nr, -1).sum(axis=1), out=ip[1:])
                        blk = sp.csr_matrix(
                            (vv.ravel()[keep], np.broadcast_to(cc[:, None, :], vv.shape).ravel()[keep], ip),
                            shape=(nr, nc))
                    else:
                        blk = sp.csr_matrix((nr, nc))
                else:
                    co = coos[t]
                    if co.rows:
                        blk = sp.csr_matrix(
                            (np.concatenate(co.vals), (np.concatenate(co.rows), np.concatenate(co.cols))),
                            shape=(nr, nc))
                    else:
                        blk = sp.csr_matrix((nr, nc))
                blocks.append(blk)
            J = sp.vstack(blocks, format="csr")
            out["J"] = J
            cm = self.column_map()
            if cm is not None:
                out["column_map"] = cm
            pr = [3 * np.arange(N)[:, None] + e3 + term_rows["data"].start]
            if cfg.lambda_norm > 0:
                pr.append(3 * np.arange(N)[:, None] + e3 + term_rows["normals"].start)
            out["point_rows"] = np.concatenate(pr, axis=1)
            if "instance" in grams:
                sl = term_rows["instance"]
                out["known_gram"] = (np.arange(sl.start, sl.stop), grams["instance"])
        return out

    def _frame_terms(self, f: int, state: State, basis: SurfaceBasis, jacobian: bool) -> dict[str, Any]:
        """Frame f's rows: its points' data and normal residuals, its model-to-data
        rows (:mod:`ahs.fit.data_terms`), and (with ``jacobian``) the fixed-width
        Jacobian rows of its points.  It returns them and changes nothing.  Measured: computing two thirds of the frames in a forked child
        while this process did the rest and the shape terms made a shape-stage Jacobian
        slower (0.84 against 0.73 s): the rows are 62 MB to send back (the padded
        supports' zeros are dropped only at assembly), and the child computed a frame
        in 39 ms against 23 ms here."""
        cfg, em, L = self.cfg, self.em, self.cfg.length_unit
        sil = self.silhouettes
        idx = self.frame_slices[f]
        out: dict[str, Any] = {"frame": f, "idx": idx, "m2d_r": None, "m2d": None, "data": None,
                               "normals": None, "cols": None, "vals": None}
        Vf = state.instance_mesh(f)
        posed = kin.pose_vertices(em.skeleton, em.weights, Vf, state.theta[f], state.kappa, jacobian)
        X = posed.points
        if sil is not None and bool(sil.usable[f]):
            r_f = np.zeros((len(em.m2d_w), 2))
            lists: tuple[list, list, list] = ([], [], [])
            self._m2d_frame(f, posed, jacobian, r_f, *lists)
            out["m2d_r"], out["m2d"] = r_f, lists
        if len(idx) == 0:
            return out
        b = SurfaceBasis(*(None if a is None else a[idx]
                           for a in (getattr(basis, fl.name) for fl in dataclasses.fields(basis))))
        cols = b.cols
        use_n = cfg.lambda_norm > 0
        surf = sample_surface(b, X[cols], second=jacobian and use_n)
        out["data"], JX_d, Juv_d = data_term(self.points[idx], surf, length_unit=L, sigma=cfg.sigma_x,
                                             kernel=cfg.kernel, weight=cfg.lambda_data, jacobian=jacobian)
        if use_n:
            out["normals"], JX_n, Juv_n = normal_term(self.normals[idx], surf, weight=cfg.lambda_norm,
                                                      jacobian=jacobian)
        if not jacobian:
            return out
        if use_n:
            JX = np.concatenate([JX_d, JX_n], axis=1)  # (n, 6, K, 3)
            Juv = np.concatenate([Juv_d, Juv_n], axis=1)
        else:
            JX, Juv = JX_d, Juv_d
        # Fixed-width rows: [V (3K) | theta (P) | kappa (S) | uv (2)], columns distinct
        # within a row (the padded support vertices are distinct, with zero weight).
        bc, bv = self._surface_columns(f, posed, cols, JX)
        ucols = self._col("corr", 2 * idx[:, None] + np.arange(2))  # (n, 2)
        if ucols is not None:
            bc.append(ucols)
            bv.append(Juv)
        if bc:
            out["cols"] = np.concatenate(bc, axis=1)  # (n, W)
            out["vals"] = np.concatenate(bv, axis=2)  # (n, R, W)
        return out

    def _surface_columns(self, f: int, posed: Any, cols: np.ndarray, JX: np.ndarray) -> tuple[list, list]:
        """Chain rows that depend on surface points of frame f through the skinning.

        Args:
            cols: (n, K) control vertices of each point's patch support.
            JX: (n, R, K, 3) derivative of each point's R residual rows with respect to
                the posed control vertices of its support.
        Returns:
            column blocks (n, w_i) and value blocks (n, R, w_i) for the rest mesh the
            frame's surface depends on (V_f or V_c), theta_f and kappa, where active.
        """
        n, R, K = JX.shape[0], JX.shape[1], JX.shape[2]
        bc, bv = [], []
        vcols = self._vcols(f, 3 * cols[:, :, None] + np.arange(3))  # (n, K, 3)
        if vcols is not None:
            JV = np.matmul(JX.transpose(0, 2, 1, 3), posed.d_vertices[cols]).transpose(0, 2, 1, 3)  # (n, R, K, 3)
            bc.append(vcols.reshape(n, 3 * K))
            bv.append(JV.reshape(n, R, 3 * K))
        JXf = JX.reshape(n, R, 3 * K)
        tcols = self._col("theta", np.arange(self.P), f)
        if tcols is not None:
            bc.append(np.broadcast_to(tcols, (n, self.P)))
            bv.append(np.matmul(JXf, posed.d_theta[cols].reshape(n, 3 * K, self.P)))
        kcols = self._col("kappa", np.arange(self.S))
        if kcols is not None:
            bc.append(np.broadcast_to(kcols, (n, self.S)))
            bv.append(np.matmul(JXf, posed.d_kappa[cols].reshape(n, 3 * K, self.S)))
        return bc, bv

    def _m2d_frame(self, f: int, posed: Any, jacobian: bool, r_out: np.ndarray,
                   rows: list, cols_out: list, vals: list) -> None:
        """Model-to-data rows of frame f (:func:`ahs.fit.data_terms.model_to_data_term`
        over the model's surface samples) into ``r_out`` ((n_samples, 2)) and, chained
        through the skinning, the COO lists."""
        em, sil, cfg = self.em, self.silhouettes, self.cfg
        assert sil is not None and em.m2d_w is not None
        n_s = len(em.m2d_w)
        cols = em.m2d_cols
        x = np.einsum("nk,nkd->nd", em.m2d_w, posed.points[cols])  # (S, 3) camera frame
        k, r, JX = model_to_data_term(x, em.m2d_w, sil, f, weight=cfg.lambda_m2d, occupied_m=cfg.m2d_occupied_m,
                                      sigma_px=cfg.m2d_sigma_px, jacobian=jacobian)
        if len(k) == 0:
            return
        r_out[k] = r
        if not jacobian:
            return
        row0 = 2 * (f * n_s + k)  # (n,)
        rr = row0[:, None] + np.arange(2)  # (n, 2)
        bc, bv = self._surface_columns(f, posed, cols[k], JX)
        if bc:
            cc = np.concatenate(bc, axis=1)  # (n, Wd)
            vv = np.concatenate(bv, axis=2)  # (n, 2, Wd)
            rows.append(np.broadcast_to(rr[:, :, None], vv.shape).ravel())
            cols_out.append(np.broadcast_to(cc[:, None, :], vv.shape).ravel())
            vals.append(vv.ravel())

    @property
    def point_blocks(self) -> tuple[int, int]:
        """(number, size) of the per-point unknown blocks at the end of the columns:
        the correspondences, 2 each, when active."""
        return self.layout.n_point_blocks, 2

    def clip_step(self, delta: np.ndarray) -> np.ndarray:
        """Scale each point's (du, dv) down to norm <= ``max_uv_step`` (patch-parameter units).

        The linear model of S(u) is only valid over a fraction of a patch; without this,
        points beyond the model's silhouette ask for huge tangential slides that spoil the
        whole step.  Other unknowns are left as solved.
        """
        max_uv = self.max_uv_step
        if "corr" not in self.layout.offsets or not np.isfinite(max_uv):
            return delta
        o = self.layout.offsets["corr"]
        d = delta.copy()
        uvd = d[o:].reshape(self.N, 2)
        nrm = np.linalg.norm(uvd, axis=1)
        scale = np.minimum(1.0, max_uv / np.maximum(nrm, 1e-300))
        uvd *= scale[:, None]
        return d

    def column_map(self) -> sp.csr_matrix | None:
        """The change of variables LM solves in, or None: instances as offsets.

        LM's state keeps the instance meshes V_f (so the data rows of a frame touch
        only V_f, and J stays sparse), but the L2 term (lambda_L2 = 200) ties every
        V_f to the core so tightly that in those coordinates the shape's common mode
        (core and all instances moving together, seen only through the data) is badly
        conditioned: CG with a block-Jacobi preconditioner took 130 iterations on the
        15-frame problem.  LM therefore solves for ``(V_c, D_f = V_f - V_c, ...)``:
        ``x = T x'`` with T the identity except ``dV_f = dV_c + dD_f``.  The undamped
        step is the same; Marquardt's scaling is taken in the new coordinates.
        Measured (15 frames x 800 points, one shape-stage system): 31 CG iterations
        with :meth:`precond_blocks`' preconditioner, against 130.
        """
        lay = self.layout
        if not self.use_instances or "inst" not in lay.offsets or "core" not in lay.offsets:
            return None
        if self._column_map is None:
            n = lay.n
            eye3M = np.arange(3 * self.M)
            core = self._col("core", eye3M)
            rows = [np.arange(n)] + [self._col("inst", eye3M, f) for f in range(self.F)]
            cols = [np.arange(n)] + [core] * self.F
            r, c = np.concatenate(rows), np.concatenate(cols)
            self._column_map = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
        return self._column_map

    def precond_blocks(self) -> "BlockPreconditioner":
        """CG's block-Jacobi preconditioner (in the coordinates of :meth:`column_map`):
        the shared shape [core, kappa] factorised as one sparse block, each frame's pose
        theta_f as a dense block, and each instance vertex's 3 offsets as a 3 x 3 block
        (the L2 term makes the offsets nearly diagonal)."""
        from ahs.fit.lm import BlockPreconditioner

        lay = self.layout
        g = [self._col(b, np.arange(lay.sizes[b])) for b in ("core", "kappa") if b in lay.offsets]
        sparse = (np.concatenate(g),) if g else ()
        dense = []
        if "theta" in lay.offsets:
            dense.append(np.stack([self._col("theta", np.arange(self.P), f) for f in range(self.F)]))
        if "inst" in lay.offsets:
            dense.append(np.concatenate([self._col("inst", np.arange(3 * self.M), f).reshape(self.M, 3)
                                         for f in range(self.F)]))
        return BlockPreconditioner(sparse=sparse, dense=tuple(dense))

    def _place(self, co: _Coo, blocks: dict[str, Any], row_offset: int = 0) -> None:
        """A pure term's Jacobian blocks (block name -> matrix over that block's own
        columns, all frames of a per-frame block) into ``co``, where the layout has them."""
        for block, Jm in blocks.items():
            if block not in self.layout.offsets:
                continue
            if isinstance(Jm, np.ndarray):  # dense: every entry, as the sparse pattern is fixed
                rows, cols = np.indices(Jm.shape)
                co.add(row_offset + rows.ravel(), self._col(block, cols.ravel()), Jm.ravel())
            else:
                Jm = sp.coo_matrix(Jm)
                co.add(row_offset + Jm.row, self._col(block, Jm.col), Jm.data)

    def _add_sparse(self, co: _Coo, Jm: sp.spmatrix, block: str, frame: int = 0, row_offset: int = 0) -> None:
        cols = self._col(block, np.arange(Jm.shape[1]), frame)
        if cols is None:
            return
        c = Jm.tocoo()
        co.add(row_offset + c.row, cols[c.col], c.data)

    # -- LM interface -------------------------------------------------------- #

    def retract(self, state: State, delta: np.ndarray) -> State:
        """Apply an LM step: additive on every block, :func:`loop.walk` on (face, uv)."""
        lay = self.layout
        kw: dict[str, Any] = {}
        def part(b):
            o = lay.offsets[b]
            return delta[o : o + lay.sizes[b]]
        if "core" in lay.offsets:
            kw["core"] = state.core + part("core").reshape(self.M, 3)
        if "kappa" in lay.offsets:
            kw["kappa"] = state.kappa + part("kappa")
        if "theta" in lay.offsets:
            kw["theta"] = state.theta + part("theta").reshape(self.F, self.P)
        if "inst" in lay.offsets:
            kw["inst"] = state.inst + part("inst").reshape(self.F, self.M, 3)
        if "corr" in lay.offsets:
            fi, uv = loop.walk(self.em.patches, state.face_idx, state.uv, part("corr").reshape(self.N, 2))
            kw["face_idx"], kw["uv"] = fi, uv
        return state.replace(**kw)

    def _shape_terms(self, state: State, jacobian: bool, rotations: dict[str, Any] | None,
                     rs: dict[str, np.ndarray], coos: dict[str, "_Coo"], rot_out: dict[str, Any],
                     grams: dict[str, sp.csr_matrix] | None = None) -> None:
        """The terms that depend on the shape alone (core, instance, skeleton, L2):
        their residuals into ``rs``, Jacobian entries into ``coos``, ARAP rotations into
        ``rot_out``.  A problem in which no shape block moves (a pose stage) computes
        them once: they are constant there, and their ARAP rotations (an SVD per
        vertex and mesh) were a tenth of a pose stage's time."""
        fixed = not ({"core", "inst", "kappa"} & set(self.layout.offsets)) and rotations is None
        c = self._shape_cache
        if fixed and c is not None and np.array_equal(c[0], state.core) and np.array_equal(c[1], state.kappa) \
                and (c[2] is None if state.inst is None else (c[2] is not None and np.array_equal(c[2], state.inst))):
            rs.update(c[3])  # read only: the stacked residual vector is a new array
            rot_out.update(c[4])
            return
        cfg, em, L = self.cfg, self.em, self.cfg.length_unit
        M = self.M
        e3 = np.arange(3)
        # Core ARAP against the retargeted template.
        T = kin.retarget(em.skeleton, em.weights, em.template, state.kappa, jacobian=True)
        sp_ = em.spokes
        sc = np.sqrt(cfg.lambda_core) * L
        Rc = None if rotations is None else rotations.get("core")
        r_core, Rc = arap.arap_residuals(sp_, state.core, T.points, Rc)
        rot_out["core"] = Rc
        rs["core"] = sc * r_core.ravel()
        if jacobian:
            JXc, JYc = arap.arap_jacobians(sp_, Rc)
            self._add_sparse(coos["core"], sc * JXc, "core")
            kc = self._col("kappa", np.arange(self.S))
            if kc is not None:
                dT = T.d_kappa[sp_.i] - T.d_kappa[sp_.j]  # (E, 3, S)
                Jk = -sc * np.einsum("eab,ebs->eas", Rc[sp_.i], dT)
                coos["core"].add((3 * np.arange(sp_.n)[:, None] + e3)[:, :, None], kc[None, None, :], Jk)

        # Instance ARAP, per frame.
        si = np.sqrt(cfg.lambda_inst) * L
        r_inst = []
        if self.use_instances:
            Ri_all = np.zeros((self.F, M, 3, 3))
            for f in range(self.F):
                Rf = None if rotations is None or "inst" not in rotations else rotations["inst"][f]
                r, Rf = arap.arap_residuals(sp_, state.inst[f], state.core, Rf)
                Ri_all[f] = Rf
                off = 3 * sp_.n * f
                r_inst.append(si * r.ravel())
                if jacobian:
                    JX_, JY_ = arap.arap_jacobians(sp_, Rf)
                    self._add_sparse(coos["instance"], si * JX_, "inst", f, row_offset=off)
                    self._add_sparse(coos["instance"], si * JY_, "core", row_offset=off)
            rot_out["inst"] = Ri_all
            if jacobian and grams is not None:
                G = self._instance_gram(Ri_all, si * si)
                if G is not None:
                    grams["instance"] = G
        rs["instance"] = np.concatenate(r_inst) if r_inst else np.zeros(0)

        # Skeleton and L2 (ahs.fit.priors).
        Jpts, dJ = rest_joints(em.skeleton, state.kappa, em.regressor.leaves, jacobian=True)
        rs["skeleton"], blocks = skeleton_term(Jpts, dJ, em.regressor.A, state.core,
                                               np.sqrt(cfg.lambda_skeleton) * L)
        if jacobian:
            self._place(coos["skeleton"], blocks)
        parts, row = [], 0
        if self.use_instances:
            r, blocks = instance_l2_term(state.inst, state.core, np.sqrt(cfg.lambda_l2) * L)
            parts.append(r)
            if jacobian:
                self._place(coos["l2"], blocks)
            row = len(r)
        r, blocks = core_l2_term(state.core, T.points, T.d_kappa, np.sqrt(cfg.core_l2_weight) * L)
        parts.append(r)
        if jacobian:
            self._place(coos["l2"], blocks, row)
        rs["l2"] = np.concatenate(parts)
        if fixed:
            self._shape_cache = (state.core.copy(), state.kappa.copy(),
                                 None if state.inst is None else state.inst.copy(),
                                 {k: rs[k] for k in ("core", "instance", "skeleton", "l2")}, dict(rot_out))

    def _instance_gram(self, R: np.ndarray, w: float) -> sp.csr_matrix | None:
        """The Gram matrix (csr (n, n)) of the instance term's Jacobian rows, from the
        ARAP blocks of every frame (:func:`ahs.fit.arap.arap_gram_blocks`) with weight
        ``w`` (= sqrt(lambda_inst)^2 L^2); None when neither the instances nor the core
        are unknowns.  The pattern depends on the layout only and is built once; an
        evaluation fills in its values."""
        inst = [self._col("inst", np.arange(3 * self.M), f) for f in range(self.F)]
        core = self._col("core", np.arange(3 * self.M))
        has_inst = inst[0] is not None
        if not has_inst and core is None:
            return None
        sp_ = self.em.spokes
        M = self.M
        if self._gram_pattern is None:
            bi = np.concatenate([np.arange(M), sp_.i])
            bj = np.concatenate([np.arange(M), sp_.j])
            a = np.arange(3)
            rl = np.broadcast_to(3 * bi[:, None, None] + a[None, :, None], (len(bi), 3, 3)).ravel()
            cl = np.broadcast_to(3 * bj[:, None, None] + a[None, None, :], (len(bi), 3, 3)).ravel()
            rows, cols = [], []
            if has_inst:
                for f in range(self.F):
                    rows.append(inst[f][rl])
                    cols.append(inst[f][cl])
            if core is not None:
                rows.append(core[rl])
                cols.append(core[cl])
            if has_inst and core is not None:
                for f in range(self.F):  # (inst_f, core) and its transpose (core, inst_f)
                    rows += [inst[f][rl], core[cl]]
                    cols += [core[cl], inst[f][rl]]
            rows, cols = np.concatenate(rows), np.concatenate(cols)
            n = self.layout.n
            order = sp.csr_matrix((np.arange(len(rows), dtype=np.float64), (rows, cols)), shape=(n, n))
            if order.nnz != len(rows):
                raise AssertionError("the instance Gram pattern has repeated entries")
            rev = arap.spoke_reverse(sp_)
            xx = np.concatenate(arap.spoke_gram_blocks(sp_, np.eye(3), rev)).ravel()
            self._gram_pattern = (order.indices.copy(), order.indptr.copy(), order.data.astype(np.int64), rev, xx)
        indices, indptr, perm, rev, xx = self._gram_pattern
        # Every frame at once: (F, M, 3, 3) and (F, E, 3, 3) blocks of J_X^T J_Y, and
        # J_Y^T J_Y summed over the frames (the core is shared) with R^T R as it is.
        Ri = R[:, sp_.i]
        vals = []
        if has_inst:
            vals += [xx] * self.F
        if core is not None:
            yy_d, yy_o = arap.spoke_gram_blocks(sp_, np.einsum("feji,fejk->eik", Ri, Ri), rev)
            vals.append(np.concatenate([yy_d, yy_o]).ravel())
        if has_inst and core is not None:
            xy_d, xy_o = arap.spoke_gram_blocks(sp_, Ri, rev)
            xy = -np.concatenate([xy_d, xy_o], axis=1).reshape(self.F, -1)
            for f in range(self.F):
                vals += [xy[f], xy[f]]
        data = w * np.concatenate(vals)[perm]
        n = self.layout.n
        return sp.csr_matrix((data, indices, indptr), shape=(n, n))

    def frame_energies(self, state: State) -> np.ndarray:
        """(F,) each frame's own share of the energy: its points' data and normal
        terms, its silhouette term and its pose prior and limits (the motion term,
        which couples neighbouring frames, and the shape terms are left out).  With the
        shape fixed, two sets of poses compare frame by frame on these."""
        ev = self.evaluate(state, False)
        r, tr = ev["r"], ev["term_rows"]
        e = np.zeros(self.F)
        for t, width in (("data", 3), ("normals", 3)):
            rt = r[tr[t]]
            if len(rt):
                e += np.bincount(self.point_frame, (rt.reshape(-1, width) ** 2).sum(axis=1), minlength=self.F)
        # The silhouette and the prior rows are stacked frame by frame, the same number each.
        for t in ("m2d", "prior"):
            rt = r[tr[t]]
            if len(rt):
                e += (rt.reshape(self.F, -1) ** 2).sum(axis=1)
        return e

    def surface_points(self, state: State) -> np.ndarray:
        """(N, 3) model points S(u_n; X_f) at the current correspondences, metres."""
        out = np.zeros((self.N, 3))
        basis = surface_basis(self.em, state.face_idx, state.uv, second=False)
        for f in range(self.F):
            idx = self.frame_slices[f]
            X = kin.pose_vertices(self.em.skeleton, self.em.weights, state.instance_mesh(f),
                                  state.theta[f], state.kappa).points
            out[idx] = np.einsum("nk,nkd->nd", basis.w[idx], X[basis.cols[idx]])
        return out
