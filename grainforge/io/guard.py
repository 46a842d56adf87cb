"""What keeps a run from losing a user's data: one run per output folder at a time, outputs that never
overwrite an input or a file grainforge did not write, and a cache that verifies what it reuses.

- `OutputLock`: ``OUT/.grainforge.lock`` holds the running process's PID, host and start; a second run
  into the same folder stops with an error naming the first, and a lock left by a process that no longer
  runs is taken over with a warning.
- `Manifest`: ``OUT/.grainforge-outputs.json`` lists every file grainforge wrote into ``OUT`` (also inside
  its output folders) with its size and SHA-256. An output is replaced only when the file or folder already
  there is one it wrote, unchanged since; a foreign file, a file the user put into one of its folders, or
  one of its files the user changed stops the run before any work. An output already holding what a run
  would write is left as it is. Files in a deck folder that grainforge did not write are the results of
  running the deck: never in the way, moved to ``OUT/deck_runs/`` when the deck itself changes.
- `digest_folder` / `verify_folder`: the size and SHA-256 of every artefact of a cached stage, recorded
  when the stage ends and checked before it is reused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import time
from pathlib import Path

from ..errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "OutputLock",
    "Manifest",
    "digest_file",
    "digest_folder",
    "verify_folder",
    "check_outputs_clear_of_inputs",
    "LOCK",
    "MANIFEST",
]

LOCK = ".grainforge.lock"
MANIFEST = ".grainforge-outputs.json"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class OutputLock:
    """A lock file on an output folder, held for the life of a run (a context manager).

    Parameters
    ----------
    folder : path-like
        The output folder (created if missing).
    """

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / LOCK
        self.held = False

    def __enter__(self) -> "OutputLock":
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            probe = self.folder / f".grainforge-probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise InputError(
                f"{self.folder} cannot be the output folder ({exc.strerror or exc}): give a folder that "
                f"grainforge may create and write"
            ) from None
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                other = self._read()
                pid, host = other.get("pid"), other.get("host")
                if isinstance(pid, int) and host == me["host"] and not _alive(pid):
                    log.warning(
                        "%s: a lock left by process %d (started %s), which no longer runs: taken over",
                        self.path,
                        pid,
                        other.get("started"),
                    )
                    self.path.unlink(missing_ok=True)
                    continue
                raise InputError(
                    f"{self.folder} is in use by another grainforge run (PID {pid} on {host}, started "
                    f"{other.get('started')}): wait for it to end, or give another output folder. If "
                    f"no such run exists, delete {self.path}"
                ) from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            self.held = True
            return self
        raise InputError(f"{self.path}: cannot take the lock")

    def _read(self) -> dict:
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}

    def __exit__(self, *exc):
        if self.held:
            if self._read().get("pid") == os.getpid():
                self.path.unlink(missing_ok=True)
            self.held = False
        return False


def _files_under(folder: Path, sub: Path) -> list[str]:
    """Every file under ``sub``, relative to ``folder``, sorted."""
    return [str(f.relative_to(folder)) for f in sorted(sub.rglob("*")) if f.is_file()]


#: output folders a user runs: files in them grainforge did not write are the runs' results (kept)
DECK_SUFFIX = "_deck"

#: where the results of an earlier deck go when its deck is replaced by a changed one
DECK_RUNS = "deck_runs"


class Manifest:
    """The files grainforge wrote into an output folder, each with its size, modification time and SHA-256.

    A file grainforge did not write is *foreign*; a file it wrote that has another size or content now is
    *changed* (a user's edit). Inside a deck folder (``*_deck``) foreign files are the results of running
    the deck; they are kept (`move_deck_runs`), never in the way.

    Parameters
    ----------
    folder : path-like
        The output folder.
    """

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / MANIFEST
        #: relative path -> [size, mtime_ns, sha256], or None where only the name is known
        self.records: dict[str, list | None] = {}
        if self.path.is_file():
            try:
                listed = json.loads(self.path.read_text()).get("files", [])
            except (OSError, ValueError, AttributeError):
                listed = []
            if isinstance(listed, dict):
                self.records = {str(k): (v if isinstance(v, list) and len(v) == 3 else None) for k, v in listed.items()}
            elif isinstance(listed, list):
                self.records = {str(k): None for k in listed}
        else:
            self.records = dict.fromkeys(self._from_summary())

    @property
    def files(self) -> set[str]:
        """The names of every file grainforge wrote here."""
        return set(self.records)

    def _from_summary(self) -> set[str]:
        """An output folder written before it had a manifest: the files its summary.json lists."""
        summary = self.folder / "summary.json"
        try:
            listed = json.loads(summary.read_text()).get("files", [])
        except (OSError, ValueError, AttributeError):
            return set()
        out = set()
        for name in listed:
            p = self.folder / name
            if name.endswith("/") and p.is_dir():
                out.update(_files_under(self.folder, p))
            else:
                out.add(name.rstrip("/"))
        return out

    def _under(self, name: str) -> list[str]:
        p = self.folder / name
        return _files_under(self.folder, p) if p.is_dir() else ([name] if p.exists() else [])

    def foreign(self, name: str) -> list[str]:
        """Files at output ``name`` (a file or a folder under the output folder) that grainforge did not write."""
        return [f for f in self._under(name) if f not in self.records]

    def changed(self, name: str) -> list[str]:
        """Files at output ``name`` grainforge wrote that differ now from what it wrote (a user's edit)."""
        out = []
        for f in self._under(name):
            rec = self.records.get(f)
            if rec is None:
                continue
            st = (self.folder / f).stat()
            if st.st_size != rec[0] or (st.st_mtime_ns != rec[1] and _sha256(self.folder / f) != rec[2]):
                out.append(f)
        return out

    def holds(self, name: str, digests: dict) -> bool:
        """Whether output ``name`` is, as written by grainforge and unchanged, exactly ``digests``.

        Parameters
        ----------
        name : str
            A file or folder under the output folder.
        digests : dict
            ``{path relative to name ('' for a file): [size, sha256]}`` of what would be written.

        Returns
        -------
        bool
        """
        p = self.folder / name
        if p.is_dir():
            mine = {f for f in self._under(name) if f in self.records}
            want = {f"{name}/{k}" for k in digests}
        else:
            mine, want = ({name} if p.is_file() and name in self.records else set()), {name}
        if mine != want or self.changed(name):
            return False
        for k, (size, digest) in digests.items():
            rec = self.records.get(f"{name}/{k}" if p.is_dir() else name)
            if rec is None or rec[0] != size or rec[2] != digest:
                return False
        return True

    def record(self, name: str):
        """Note output ``name`` (a file, or a folder and what grainforge wrote in it) as written by grainforge.

        In a deck folder, files not in the folder's previous record and not just written are the deck runs'
        results and stay foreign; call it right after writing.
        """
        p = self.folder / name
        prefix = name.rstrip("/") + "/"
        self.records = {f: r for f, r in self.records.items() if not f.startswith(prefix) and f != name}
        for f in _files_under(self.folder, p) if p.is_dir() else [name]:
            st = (self.folder / f).stat()
            self.records[f] = [st.st_size, st.st_mtime_ns, _sha256(self.folder / f)]

    def move_deck_runs(self, name: str) -> Path | None:
        """Move the foreign files of deck folder ``name`` (a run's results) to ``deck_runs/NAME-TIME/``.

        Parameters
        ----------
        name : str
            The name shown in messages.

        Returns
        -------
        Path or None
            Where they went; None when there were none.
        """
        runs = self.foreign(name)
        if not runs:
            return None
        dest = self.folder / DECK_RUNS / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
        n = 1
        while dest.exists():
            n += 1
            dest = dest.with_name(f"{name}-{time.strftime('%Y%m%d-%H%M%S')}-{n}")
        for f in runs:
            target = dest / Path(f).relative_to(name)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(self.folder / f, target)
        return dest

    def save(self):
        """Write the manifest into its folder, atomically."""
        from .atomic import write_text

        write_text(self.path, json.dumps({"files": dict(sorted(self.records.items()))}, indent=0) + "\n")


def check_outputs_clear_of_inputs(destinations, inputs):
    """Raise `InputError` when an output path is, holds or lies inside an input.

    Parameters
    ----------
    destinations : iterable of Path
        Where outputs will be written.
    inputs : iterable of Path
        Files and folders the run reads.
    """
    ins = [Path(p).resolve() for p in inputs if p is not None]
    for d in destinations:
        d = Path(d).resolve()
        for i in ins:
            if d == i or i.is_relative_to(d) or (i.is_dir() and d.is_relative_to(i)):
                raise InputError(
                    f"the output {d} would overwrite the input {i}: choose another output folder "
                    f"(or another name for the input)"
                )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def digest_file(path) -> list:
    """``[size, sha256]`` of a file.

    Parameters
    ----------
    path : path-like
        The file read.

    Returns
    -------
    list
    """
    path = Path(path)
    return [path.stat().st_size, _sha256(path)]


def digest_folder(folder, *, skip=("done.json",)) -> dict:
    """``{relative path: [size, sha256]}`` of every file under ``folder`` but ``skip``.

    Parameters
    ----------
    folder : path-like
        The folder whose files are hashed.
    skip : sequence of str
        File names left out.

    Returns
    -------
    dict
    """
    folder = Path(folder)
    return {
        str(f.relative_to(folder)): [f.stat().st_size, _sha256(f)]
        for f in sorted(folder.rglob("*"))
        if f.is_file() and f.name not in skip
    }


def verify_folder(folder, recorded: dict) -> str | None:
    """None when every recorded artefact is there with its size and hash, else what is wrong (one line).

    Parameters
    ----------
    folder : path-like
        The folder checked against its record.
    recorded : dict
        `digest_folder`'s record.

    Returns
    -------
    str or None
    """
    folder = Path(folder)
    for name, (size, digest) in recorded.items():
        f = folder / name
        if not f.is_file():
            return f"{name} is missing"
        if f.stat().st_size != size:
            return f"{name} has changed size"
        if _sha256(f) != digest:
            return f"{name} has changed"
    return None
