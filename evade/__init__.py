"""evade: replay the GNSS/INS navigation filter, vehicle state estimator and LTV-MPC evasion
controller of Katriniok (RWTH Aachen, 2014) on recorded test drives.

The numerical core lives here; file formats are in :mod:`evade.formats`, presentation in
:mod:`evade.reports` and the command line in :mod:`evade.cli`.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("evade")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
