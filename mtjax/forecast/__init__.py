"""Traffic forecasters. ``propagation`` is the paper's graph-propagation model."""

from mtjax.forecast import propagation

__all__ = ["propagation"]
