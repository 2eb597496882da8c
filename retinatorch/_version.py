"""The package version, defined once (pyproject reads it: ``[tool.setuptools.dynamic]``).

It is part of every key of the on-disk cache (:mod:`retinatorch.diskcache`): a release whose cached algorithms
(mosaics, rods, PSFs, sampling tables, quantal efficiencies, interpolation tables) changed carries a new version.
"""

__version__ = "0.2.0.dev0"
