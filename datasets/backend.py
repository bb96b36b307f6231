"""The store's I/O: a local directory or an object store through ``pyarrow.fs`` (errors as StoreError)."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.fs as pafs

from safelane.core.errors import first_line
from safelane.core.fileio import fsync_path, pid_alive

from .errors import StoreError
from .ids import NAME_PATTERN, check_name
from .intents import HOST_TAG, owned_name
from .objectstore import BoundedFileSystem, ObjectStoreError, create_exclusive, open_root

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass


class StoreBackend:
    """Paths, listings, reads, durable writes and exclusive creates under a store root."""

    def __init__(self, root: str | os.PathLike) -> None:
        try:
            self.fs, self.root, self.s3 = open_root(str(root))
        except ObjectStoreError as exc:
            raise StoreError(str(exc)) from None
        self.local = self.s3 is None
        self.io = self.fs if self.local else BoundedFileSystem(self.fs, self.uri)
        """What the store itself reads and writes through: ``fs``, each call bounded on an object store
        (:class:`~.objectstore.BoundedFileSystem`). ``fs`` is the plain ``pyarrow.fs`` filesystem, for
        readers (``pyarrow.dataset``, DuckDB, polars)."""
        self.location = self.root if self.local else str(root)
        """What opens this very store in another process: the absolute path, or the URI as given."""
        if self.s3 is not None and not self._exists(self.s3.bucket):
            raise StoreError(f"store {self.uri}: bucket {self.s3.bucket!r} does not exist (or is not visible "
                             "with these credentials)")
        if self.local:
            for part in (Path(self.root), *Path(self.root).parents):
                if part.exists():
                    if not part.is_dir():
                        raise StoreError(f"store {root}: {part} is not a directory")
                    break

    def _dir(self, name: str) -> str:
        return f"{self.root}/{check_name(name)}"

    def _info(self, what: str | pafs.FileSelector):
        """``fs.get_file_info`` of a path (or of a directory's entries), its errors as StoreError."""
        try:
            return self.io.get_file_info(what)
        except OSError as exc:
            raise StoreError(f"store {self.uri}: {first_line(exc)}") from None

    def _exists(self, path: str) -> bool:
        return self._info(path).type != pafs.FileType.NotFound

    def _list(self, path: str) -> list[pafs.FileInfo]:
        return self._info(pafs.FileSelector(path))

    def _local_dirs(self, name: str, *subs: str) -> None:
        """Create the dataset's ``subs`` directories on a local store (S3 has no directories)."""
        if self.local:
            for sub in subs:
                self.io.create_dir(f"{self._dir(name)}/{sub}", recursive=True)

    def _tmp_beside(self, path: str) -> str:
        """A fresh temporary in the ``tmp`` directory of the dataset holding ``path``.

        Its name starts with the writer's process id and host (``PID-HOST-RANDOM``), so only the
        host that wrote it judges whether its writer is gone (on a filesystem shared by Ray nodes).
        """
        name = owned_name(Path(path).suffix)
        dataset = Path(path).relative_to(self.root).parts[0]
        return f"{self.root}/{dataset}/tmp/{name}"

    @property
    def uri(self) -> str:
        """The root as given to readers: a local path or ``s3://bucket/prefix``."""
        return self.root if self.s3 is None else self.s3.uri

    def _entry_names(self, path: str) -> list[str]:
        """Names in a directory, of every type.

        On a local store a dangling or looping symlink is listed too (pyarrow's listing leaves it out
        or calls it missing), so a broken manifest is reported instead of vanishing.
        """
        if not self.local:
            return [info.base_name for info in self._list(path)]
        try:
            return os.listdir(path)
        except OSError as exc:
            raise StoreError(f"store {self.uri}: cannot list {path} ({exc.strerror or exc})") from None

    def _check_regular(self, path: str, what: str) -> None:
        """Refuse a local store file that is a symbolic link or lies outside the store.

        The store holds regular files only (hard links included): a symlink could point anywhere,
        and one that dangles or loops would make a version vanish from listings instead of failing.
        """
        if not self.local:
            return
        if os.path.islink(path):
            target = os.readlink(path)
            state = "does not resolve" if not os.path.exists(path) else "is not the store's own file"
            raise StoreError(f"{what} {path} is a symbolic link (to {target}, which {state}); the store "
                             "holds only regular files: replace it with the file or remove it")
        real, root = os.path.realpath(path), os.path.realpath(self.root)
        if os.path.commonpath([real, root]) != root:
            raise StoreError(f"{what} {path} resolves to {real}, outside the store {root}")

    def read_bytes(self, path: str) -> pa.Buffer:
        """The bytes of a store file, in memory Arrow owns (hashable like ``bytes``: buffer protocol).

        Arrow-owned, not Python ``bytes``: a buffer wrapping Python memory must take the GIL when its
        last reference goes, and Arrow's pool threads may drop that reference late, even during
        interpreter shutdown, which aborts the process (see :meth:`parse_file`).
        """
        what = _kind_of(path)
        self._check_regular(path, what)
        try:  # a random-access file reads the whole object in one request; S3's input stream
            with self.io.open_input_file(path) as fh:  # fetches it in small ranges (40 MB: 7 s vs 0.15 s)
                return fh.read_buffer()
        except FileNotFoundError:
            raise StoreError(f"{what} {path} is missing; run `datasets validate`") from None
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"cannot read {what} {path} ({first_line(exc)})") from None

    def exists(self, path: str) -> bool:
        """Whether a path of this store's filesystem exists."""
        return self._exists(path)

    def dataset_dirs(self) -> list[str]:
        """Names of every dataset directory, with or without a published version."""
        if not self._exists(self.root):
            return []
        return sorted(i.base_name for i in self._list(self.root) if i.type == pafs.FileType.Directory
                      and NAME_PATTERN.fullmatch(i.base_name))

    def modified_at(self, path: str) -> float:
        """Last modification of a file, in seconds since the epoch (inf if it is gone)."""
        info = self._info(path)
        return float("inf") if info.type == pafs.FileType.NotFound else info.mtime.timestamp()

    def remove(self, path: str) -> None:
        """Delete one file (gone already is fine)."""
        try:
            self.io.delete_file(path)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise StoreError(f"store {self.uri}: cannot delete {path} ({first_line(exc)})") from None

    def _write_durably(self, final: str, data: bytes) -> None:
        """Write ``data`` to a temporary and rename it to ``final``, fsyncing both; on S3 one PUT.

        A failure (a full disk, a read-only directory) removes the temporary and is a StoreError that
        names ``final``.
        """
        if not self.local:  # a PUT is atomic: the key holds all of the bytes or none
            try:
                with self.io.open_output_stream(final) as fh:
                    fh.write(data)
            except OSError as exc:
                raise StoreError(f"store {self.uri}: cannot write {final} ({first_line(exc)})") from None
            return
        tmp = self._tmp_beside(final)
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, final)
            fsync_path(Path(final).parent)
        except OSError as exc:
            Path(tmp).unlink(missing_ok=True)
            raise StoreError(f"cannot write {final} ({exc.strerror or first_line(exc)})") from None

    def _link_or_copy(self, src: str, dst: str) -> None:
        """Hard-link ``src`` to ``dst`` (a durable copy across filesystems), its time renewed."""
        tmp = self._tmp_beside(dst)
        try:
            os.link(src, tmp)
        except OSError:     # another filesystem: a durable copy
            self._write_durably(dst, self.read_bytes(src).to_pybytes())
            return
        try:
            os.utime(tmp)   # the inode's time, which source and link share: young for gc
            os.replace(tmp, dst)
            fsync_path(Path(dst).parent)
        except OSError as exc:
            Path(tmp).unlink(missing_ok=True)
            raise StoreError(f"store {self.uri}: cannot link {dst} ({exc.strerror or exc})") from None

    def _create_exclusive(self, path: str, text: str) -> bool:
        """Create ``path`` with ``text`` unless it exists; False if another writer got there first."""
        if self.s3 is not None:
            try:
                return create_exclusive(self.s3, path, text.encode())
            except ObjectStoreError as exc:
                raise StoreError(f"{exc}; the version may be published already: run the command again (it "
                                 "finds its own version instead of publishing it twice)") from None

        tmp = self._tmp_beside(path)
        try:
            with open(tmp, "w") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            os.link(tmp, path)  # atomic, and fails if the version exists
        except FileExistsError:
            return False
        except OSError as exc:
            raise StoreError(f"cannot write {path} ({exc.strerror or first_line(exc)}); nothing was "
                             "published") from None
        finally:
            Path(tmp).unlink(missing_ok=True)
        try:
            fsync_path(Path(path).parent)
        except OSError as exc:  # the manifest exists: the version is published
            sys.stderr.write(f"warning: could not fsync {Path(path).parent} ({exc.strerror})\n")
        return True

    def _clean_stale_tmp(self, directory: str) -> None:
        """Remove temporaries of this host's publishers that are no longer running (crashed or killed).

        Another host's temporaries are left alone (its process ids mean nothing here): ``datasets gc``
        removes them after the grace period.
        """
        tmp_dir = f"{directory}/tmp"
        for info in self.io.get_file_info(pafs.FileSelector(tmp_dir)):
            pid, _, rest = info.base_name.partition("-")
            host = rest.rsplit("-", 1)[0] if "-" in rest else HOST_TAG  # no host: an older name
            if pid.isdigit() and host == HOST_TAG and not pid_alive(int(pid)):
                try:
                    self.io.delete_file(info.path)
                except FileNotFoundError:  # another publisher cleaned it first
                    pass


def _kind_of(path: str) -> str:
    """What a store file is, by its directory: a data file, an episode index or a manifest."""
    parent = Path(path).parent.name
    return {"index": "episode index", "manifests": "manifest"}.get(parent, "data file")
