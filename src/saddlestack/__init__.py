"""saddlestack: saddle points, extrema and oriented stacks of CMB maps.

Implements Jow, Contreras, Scott & Bunn, "Taller in the saddle: constraining CMB physics
using saddle points". Conventions: HEALPix RING, µK, radians, COSMO polarisation.
"""
from importlib import import_module as _import_module
from importlib import metadata as _metadata

from .errors import InputError, PerformanceWarning

#: Public name -> the submodule that defines it. They are imported on first use (PEP 562), so
#: ``import saddlestack`` and ``saddlestack --help`` do not pay for healpy, scipy and astropy
#: (2.2 s on the reference machine), nor do the figure and ensemble worker processes.
_LAZY = {
    "read_planck": "io", "read_planck_halfdiff": "io", "read_sky": "io", "write_sky": "io",
    "simulate_sky": "sims",
    "POLARIZATION_CONVENTION": "conventions", "RADIAL_SIGN": "conventions", "radial_stokes": "conventions",
    "Sky": "sky",
    "CriticalPoints": "critical", "find_critical_points": "critical",
    "Derivatives": "hessian", "derivatives": "hessian",
    "FIDUCIAL_PARAMS": "spectra", "Spectra": "spectra", "camb_spectra": "spectra",
    "Stack": "stacking", "stack": "stacking",
}


def __getattr__(name):
    if name in _LAZY:
        value = getattr(_import_module(f".{_LAZY[name]}", __name__), name)
    else:
        try:  # the four listed submodules, and any other (saddlestack.pipeline, .threads, ...)
            value = _import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


try:
    __version__ = _metadata.version("saddlestack")
except _metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "InputError",
    "PerformanceWarning",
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
