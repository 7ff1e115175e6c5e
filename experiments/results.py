"""Writing results atomically (temp file + rename), with their config: ``mtjax.files``' writer."""

from __future__ import annotations

from mtjax.files import write_json_atomic
from sumo_shell.demand import key_fields as spec_fields

__all__ = ["write_json_atomic", "spec_fields"]
