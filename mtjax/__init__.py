"""mtjax: JAX kernels for large-scale mixed traffic control.

The core never imports SUMO. Public API::

    from mtjax import RoadGraph, sensing, propagation, shortage, routing, metrics
"""

from mtjax.graph import RoadGraph, predecessor_table

__all__ = ["RoadGraph", "predecessor_table"]
__version__ = "0.1.0"
