"""mtjax: JAX kernels for large-scale mixed traffic control.

The core never imports SUMO. Public API::

    from mtjax import RoadGraph, sensing, propagation, shortage, routing, metrics
"""

from mtjax import metrics, routing, sensing, shortage
from mtjax.forecast import propagation
from mtjax.graph import RoadGraph, max_degree, padded_neighbours, predecessor_table

__all__ = [
    "RoadGraph",
    "predecessor_table",
    "padded_neighbours",
    "max_degree",
    "sensing",
    "propagation",
    "shortage",
    "routing",
    "metrics",
]
__version__ = "0.1.0"
