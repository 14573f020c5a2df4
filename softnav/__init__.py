"""softnav: FEM-based control of fluidic soft manipulators for intracavitary navigation."""

#: semantic version, bumped with every change that changes a result (CHANGELOG.md); part of
#: every pipeline stage's cache key, so a new release re-runs what it may change
__version__ = "0.8.0"
