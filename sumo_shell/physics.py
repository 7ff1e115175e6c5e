"""Junction physics of a coordination run: an explicit, recorded choice.

* ``priority`` (default): the RV-controlled junctions are unsignalized
  priority junctions (``sumo_shell.unsignalize``); human drivers yield by
  SUMO's right-of-way rules.
* ``allgreen``: the paper's reference code: the network keeps its lights and
  every program at an RV-controlled junction is forced to all-green ``G``, so
  no driver yields there.

Both always run with SUMO's junction collision check on
(``--collision.check-junctions true``): collisions inside junctions are
counted, never hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PHYSICS", "Physics", "PhysicsError", "COLLISION_ARGS", "SPEED_BOUNDS"]

PHYSICS = ("priority", "allgreen")
COLLISION_ARGS = ("--collision.check-junctions", "true")
# What the reservation assumes of each driver's top speed (``phase_control.PhaseControlConfig.speed_bound``):
# its own (SUMO's speed factor times the limit), or one 1.25x cap for every driver.
SPEED_BOUNDS = ("vehicle", "cap")


class PhysicsError(ValueError):
    """An unknown physics mode."""


@dataclass(frozen=True)
class Physics:
    """``mode``: one of ``PHYSICS``."""

    mode: str = "priority"

    def __post_init__(self) -> None:
        if self.mode not in PHYSICS:
            raise PhysicsError(f"unknown physics {self.mode!r}; choose from {', '.join(PHYSICS)}")

    @property
    def unsignalizes(self) -> bool:
        """The RV-controlled junctions lose their lights (else they keep them, forced green)."""
        return self.mode == "priority"

    def sumo_args(self) -> tuple[str, ...]:
        return COLLISION_ARGS
