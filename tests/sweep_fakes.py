"""Fake sweep jobs (no SUMO) for the runner tests; importable by spawned workers."""

from __future__ import annotations

import os
import signal
from dataclasses import asdict, dataclass
from pathlib import Path

from experiments.sweep.jobs import job_key


@dataclass(frozen=True)
class FakeJob:
    """A job whose behaviour is chosen by the test.

    ``behaviour``: ``ok``; ``raise`` (a ValueError while ``flag`` exists);
    ``kill_once`` (SIGKILLs its worker the first time, marked by ``flag``);
    ``kill`` (always SIGKILLs its worker); ``files`` (writes an artefact); ``sleep``
    (writes a temp file into the job's scratch folder, then sleeps ``flag`` seconds); ``cpus``
    (records the CPUs its worker may run on, after sleeping ``flag`` seconds, so that jobs overlap).
    """

    name: str
    behaviour: str = "ok"
    flag: str = ""
    kind: str = "fake"

    def config(self) -> dict:
        return {"name": self.name, "behaviour": self.behaviour}

    def key(self) -> str:
        return job_key(self.kind, self.config())

    def run(self, folder: Path) -> tuple[dict, list[str]]:
        if self.behaviour == "raise" and Path(self.flag).exists():
            raise ValueError(f"{self.name} was told to fail")
        if self.behaviour == "kill_once" and not Path(self.flag).exists():
            Path(self.flag).write_text("killed once")
            os.kill(os.getpid(), signal.SIGKILL)
        if self.behaviour == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if self.behaviour == "sleep":
            import tempfile
            import time

            with tempfile.NamedTemporaryFile(delete=False) as fh:  # lands in the job's scratch folder
                fh.write(b"half")
            time.sleep(float(self.flag))
        if self.behaviour == "cpus":
            import time

            time.sleep(float(self.flag or 0))
            return {"job": asdict(self), "cpus": sorted(os.sched_getaffinity(0))}, []
        files = []
        if self.behaviour == "files":
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "out.txt").write_text(self.name)
            files = ["out.txt"]
        return {"job": asdict(self), "value": len(self.name)}, files


def temp_folder_then_sleep(parent: str, seconds: float) -> None:
    """A job holding a ``TemporaryDirectory`` under ``parent`` (as the coordination jobs do) while it sleeps."""
    import tempfile
    import time

    with tempfile.TemporaryDirectory(prefix="mtjax_fake_", dir=parent):
        time.sleep(seconds)
