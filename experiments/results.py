"""Writing results atomically (temp file + rename), with their config: ``mtjax.files``' writer."""

from __future__ import annotations

from dataclasses import asdict

from mtjax.files import write_json_atomic

__all__ = ["write_json_atomic", "spec_fields"]


def spec_fields(spec) -> dict:
    """A job spec's fields for its key.

    ``demand_scale`` only where it is not 1 and ``demand`` only where given (keys from
    before they existed stay valid); a user's demand by its files' content, not their paths.
    """
    d = asdict(spec)
    if d.get("demand_scale", 1.0) == 1.0:
        d.pop("demand_scale", None)
    if "demand" in d:
        demand = getattr(spec, "demand", None)
        if demand is None:
            d.pop("demand")
        else:
            d["demand"] = demand.identity()
    return d
