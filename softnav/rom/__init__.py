"""Hyper-reduced online model of the FEM model (issue 12): local affine bases on a lattice
of full FEM states (:mod:`softnav.rom.local`), the rotational symmetry of the snapshots
(:mod:`softnav.rom.basis`), ECSW hyper-reduction of the rubber cells per lattice box
(:mod:`softnav.rom.box_ecsw`, :mod:`softnav.rom.ecsw`, :mod:`softnav.rom.sampled`), the
reduced model of a box and its Newton solver (:mod:`softnav.rom.model`), and the builder
from a sweep (:mod:`softnav.rom.build`). docs/rom.md describes the method and the
measurements."""
