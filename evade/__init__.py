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

# In a source checkout, formats/, reports/ and cli/ sit beside evade/ (the design card) and are
# installed as evade.formats, evade.reports and evade.cli. When evade itself is imported from the
# checkout (the repository root first on sys.path, e.g. `python -m evade.cli` run there), let
# those subpackages resolve from the checkout too instead of failing to import.
import os as _os

_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if all(_os.path.isfile(_os.path.join(_root, d, "__init__.py")) for d in ("formats", "reports", "cli")):
    __path__.append(_root)  # noqa: F821 - the package's own __path__
del _os, _root
