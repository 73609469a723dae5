"""Theory of CMB critical points and stacks: expected statistics of Gaussian fields.

* :mod:`.points` — Kac–Rice counts and |det H|-weighted Hessian statistics per kind.
* :mod:`.profiles` — mean T, Q, U, Qr, Ur, E, B patches around critical points (flat, curved).
* :mod:`.compare` — residuals, χ² and amplitude fits of a stack against a model, the check
  that both share their conventions, and :func:`compare_stack`, the analysis of a stack.

Derivations and the places where the paper is wrong: ``docs/theory.md``.
"""
from .compare import (FLAT_MAX_SIZE, PIXEL_BIN_AVERAGE, SPOT_T_RADIUS, SPOT_T_RING, SPOT_THRESHOLDS,
                      select_spots,
                      Comparison, StackComparison, check_conventions, compare, compare_stack,
                      simulation_covariance)
from .points import (KINDS, HessianMoments, PointStatistics, det_weight, hessian_moments,
                     kac_rice_integral, point_counts)
from .profiles import (PROFILE_FIELDS, ModelStack, ProfileBiases, extremum_profile, model_stack,
                       profile_biases, saddle_profile)

__all__ = ["KINDS", "HessianMoments", "PointStatistics", "hessian_moments", "point_counts",
           "kac_rice_integral", "det_weight",
           "PROFILE_FIELDS", "ProfileBiases", "profile_biases", "saddle_profile", "extremum_profile",
           "ModelStack", "model_stack", "Comparison", "compare", "check_conventions",
           "simulation_covariance", "StackComparison", "compare_stack", "SPOT_THRESHOLDS", "select_spots",
           "FLAT_MAX_SIZE", "PIXEL_BIN_AVERAGE", "SPOT_T_RADIUS", "SPOT_T_RING"]
