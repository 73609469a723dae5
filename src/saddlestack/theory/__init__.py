"""Theory of CMB critical points and stacks: expected statistics of Gaussian fields.

* :mod:`.points` — Kac–Rice counts and |det H|-weighted Hessian statistics per kind.
* :mod:`.profiles` — mean T, Q, U, Qr, Ur, E, B patches around critical points (flat, curved).
* :mod:`.compare` — residuals, χ² and amplitude fits of a stack against a model.
"""
from .compare import Comparison, compare, simulation_covariance
from .points import KINDS, HessianMoments, PointStatistics, hessian_moments, point_counts
from .profiles import (PROFILE_FIELDS, ProfileBiases, extremum_profile, model_stack, profile_biases,
                       saddle_profile)

__all__ = ["KINDS", "HessianMoments", "PointStatistics", "hessian_moments", "point_counts",
           "PROFILE_FIELDS", "ProfileBiases", "profile_biases", "saddle_profile", "extremum_profile",
           "model_stack", "Comparison", "compare", "simulation_covariance"]
