"""softnav: FEM-based control of fluidic soft manipulators for intracavitary navigation."""

__version__ = "0.1.0"
