"""Output folders and files that never lose what mtjax did not write.

A command that writes a folder claims it first (:func:`claim_folder`):

- a missing or empty folder becomes its own, with a manifest
  (``.mtjax-output.json``: the command, its configuration and the SHA-256 of
  that configuration, and the names it wrote);
- a folder whose manifest names the same command and configuration is its
  own earlier output: the command resumes or refreshes it;
- anything else (another configuration, another command, a folder without a
  manifest that holds files, a path that is a file) is refused with one line,
  unless ``--overwrite`` is given; then the command removes only the entries
  its old manifest lists (never anything else) and writes its own.

If the command fails and its folder holds nothing but the manifest, the folder
(when the command created it) or the manifest goes again, so a failed run leaves
nothing behind. Single files are claimed with :func:`claim_file`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from experiments.common import CliError
from mtjax.files import remove_stale_parts, write_json_atomic

__all__ = ["MANIFEST", "OutputFolder", "claim_folder", "claim_file", "config_difference", "config_sha256", "config_of", "side_file_names"]

MANIFEST = ".mtjax-output.json"
OUTPUT_FORMAT = 1  # bump when what a command writes changes meaning


def config_sha256(config: dict) -> str:
    """SHA-256 of a configuration's canonical JSON."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def config_of(args: Any, *, drop: tuple[str, ...] = (), **extra: Any) -> dict:
    """The result-relevant part of parsed arguments: every flag except the ones that change no number.

    ``drop`` names further flags to leave out; ``extra`` adds fields (the network's hash).
    """
    skip = {"fn", "func", "out", "overwrite", "workers", "quiet", "resume", "job_timeout", *drop}  # fn/func: the handler
    cfg = {k: v for k, v in sorted(vars(args).items()) if k not in skip and not k.endswith("_command") and k != "command"}
    cfg.update(extra)
    cfg["output_format"] = OUTPUT_FORMAT
    return json.loads(json.dumps(cfg, default=str))


def config_difference(old: dict, new: dict) -> str:
    """One line naming the first fields two configurations differ in."""
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    shown = ", ".join(f"{k}={old.get(k)!r} there, {new.get(k)!r} now" for k in keys[:2])
    return shown + (f" and {len(keys) - 2} more" if len(keys) > 2 else "")


@dataclass
class OutputFolder:
    """A claimed output folder. ``own(name)`` records an entry (a file or folder directly inside) as this command's."""

    path: Path
    command: str
    config: dict
    created: bool
    entries: list[str] = field(default_factory=list)

    def own(self, name: str) -> Path:
        """Records ``name`` as written by this command and returns ``path / name``."""
        if name not in self.entries:
            self.entries.append(name)
            self._save()
        return self.path / name

    def _save(self) -> None:
        write_json_atomic(self.path / MANIFEST, {
            "command": self.command, "config": self.config, "config_sha256": config_sha256(self.config),
            "entries": sorted(self.entries),
        })  # fmt: skip

    def release_if_empty(self) -> None:
        """After a failure: drop the manifest (and the folder, if this call made it) when nothing else was written."""
        rest = [p for p in self.path.iterdir() if p.name != MANIFEST and not _empty_tree(p)] if self.path.is_dir() else []
        if rest:
            return
        for p in self.path.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        if self.created:
            self.path.rmdir()

    def __enter__(self) -> OutputFolder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.release_if_empty()


def _empty_tree(p: Path) -> bool:
    return p.is_dir() and not p.is_symlink() and all(_empty_tree(c) for c in p.iterdir())


def _remove_entries(folder: Path, entries: list[str]) -> None:
    for name in entries:
        p = folder / name
        if Path(name).name != name or name in ("", ".", ".."):  # a manifest names entries directly inside only
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _check_parent(path: Path, flag: str) -> None:
    """Refuses, before any work, a path that cannot be created: a file where a parent folder would go,
    or a nearest existing folder this user cannot write into."""
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    other = f"give another {flag}" if flag.startswith("--") else "move it away"
    if not parent.is_dir():
        raise CliError(f"{flag} {path}: {parent} is a file, so no folder can be made there; {other}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{flag} {path}: the folder {parent} is not writable; "
                       + (other if flag.startswith("--") else "make it writable or write the report elsewhere"))


def claim_folder(path: str | Path, command: str, config: dict, *, overwrite: bool = False, flag: str = "--out") -> OutputFolder:
    """Claims ``path`` for ``command`` with ``config`` (see the module docstring); a refusal is a ``CliError``."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise CliError(f"{flag} {folder} is a file, not a folder; " + ("give a folder path" if flag.startswith("--") else "move it away"))
    if not folder.exists():
        _check_parent(folder, flag)
        try:
            folder.mkdir(parents=True)
        except OSError as e:
            raise CliError(f"{flag} {folder}: cannot create the folder ({e.strerror or e})") from None
        out = OutputFolder(folder, command, config, created=True)
        out._save()
        return out
    remove_stale_parts(folder, recursive=True)
    other = f"give another {flag}" if flag.startswith("--") else "move it away"
    manifest = folder / MANIFEST
    old = None
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
            if not isinstance(old, dict):
                old = None
        except (OSError, json.JSONDecodeError):
            old = None
    if old is not None:
        same = old.get("command") == command and old.get("config_sha256") == config_sha256(config)
        if same:
            return OutputFolder(folder, command, config, created=False, entries=list(old.get("entries", [])))
        only_manifest = all(p.name == MANIFEST or _empty_tree(p) for p in folder.iterdir())
        if not overwrite and not only_manifest:  # a manifest with nothing written yet (a killed run): empty
            what = (f"the output of `{old.get('command')}`" if old.get("command") != command
                    else f"an output of another configuration ({config_difference(old.get('config', {}), config)})")  # fmt: skip
            raise CliError(f"{flag} {folder} holds {what}; {other}, or --overwrite to replace mtjax's files there")
        _remove_entries(folder, [str(e) for e in old.get("entries", [])])
    elif any(p.name != MANIFEST for p in folder.iterdir()) and not overwrite:
        raise CliError(f"{flag} {folder} is not empty and was not written by `{command}`; {other}, "
                       "or --overwrite to write into it (only the files mtjax writes are replaced)")  # fmt: skip
    out = OutputFolder(folder, command, config, created=False)
    out._save()
    return out


def claim_file(path: str | Path, *, overwrite: bool, ours: Callable[[Path], bool] | None = None, flag: str = "--out") -> Path:
    """Checks that ``path`` may be written: missing, recognised by ``ours``, or ``overwrite`` given."""
    p = Path(path)
    if p.is_dir():
        raise CliError(f"{flag} {p} is a folder, not a file")
    if not p.exists():
        _check_parent(p, flag)
    if p.exists() and not overwrite and not (ours is not None and ours(p)):
        raise CliError(f"{flag} {p} exists and was not written by mtjax; give another {flag}, or --overwrite to replace it")
    return p


def side_file_names(side: Path, key: str, command: str) -> Callable[[Path], bool]:
    """``ours`` for the outputs of one command: the JSON file ``side`` records ``key`` starting with ``command``."""

    def ours(_: Path) -> bool:
        try:
            return str(json.loads(side.read_text()).get(key, "")).startswith(command)
        except (OSError, ValueError, AttributeError):
            return False

    return ours
