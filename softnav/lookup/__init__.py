"""The sample table F, targeting points s_i and KD-tree neighbour queries."""

from softnav.lookup.table import SampleTable, build_targets

__all__ = ["SampleTable", "build_targets"]
