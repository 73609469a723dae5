"""saddlestack: saddle points, extrema and oriented stacks of CMB maps.

Implements Jow, Contreras, Scott & Bunn, "Taller in the saddle: constraining CMB physics
using saddle points". Conventions: HEALPix RING, µK, radians, COSMO polarisation.
"""
from importlib import metadata as _metadata

from .errors import InputError
from .io import read_planck, read_planck_halfdiff, read_sky, write_sky
from .sims import simulate_sky
from .conventions import POLARIZATION_CONVENTION, RADIAL_SIGN, radial_stokes
from .sky import Sky
from . import birefringence, ensemble, fourier_bessel, theory
from .critical import CriticalPoints, find_critical_points
from .hessian import Derivatives, derivatives
from .spectra import FIDUCIAL_PARAMS, Spectra, camb_spectra
from .stacking import Stack, stack

try:
    __version__ = _metadata.version("saddlestack")
except _metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "InputError",
    "Sky",
    "Spectra",
    "FIDUCIAL_PARAMS",
    "POLARIZATION_CONVENTION",
    "camb_spectra",
    "simulate_sky",
    "read_sky",
    "write_sky",
    "read_planck",
    "read_planck_halfdiff",
    "Derivatives",
    "derivatives",
    "CriticalPoints",
    "find_critical_points",
    "Stack",
    "stack",
    "radial_stokes",
    "RADIAL_SIGN",
    "theory",
    "fourier_bessel",
    "ensemble",
    "birefringence",
]
