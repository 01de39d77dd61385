"""Writing a file atomically: every file the package writes whole (configs, summaries, logs that are
rewritten, evaluation scores, videos, plots) goes through `atomic_path`.

The new content goes to a temporary file of a name that nothing else has (made with O_EXCL, so no
writer ever truncates a file that exists, whatever the path: a symlink at the destination is
replaced, never written through), in the destination's own folder (one file system, so the rename
is atomic), flushed to disk, then renamed onto the destination. A crash or an error at any moment
leaves the destination as it was, and the temporary file is removed on an error.
"""

import contextlib
import os
import pathlib

PARTIAL = ".partial"
"""What a temporary file's name holds: `.<stem>.partial<n><suffix>` beside its destination."""


def is_partial(name: str) -> bool:
    """True for the name of a temporary file of `atomic_path` (left behind only by a kill)."""
    return name.startswith(".") and PARTIAL in name


def _reserve(path: pathlib.Path) -> pathlib.Path:
    """A new, empty file beside `path`, of a name no file had (the suffix kept: writers such as
    matplotlib and imageio pick the format by it)."""
    for n in range(1000):
        partial = path.with_name(f".{path.stem}{PARTIAL}{n}{path.suffix}")
        try:
            with open(partial, "x"):
                return partial
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {str(path)!r}")


@contextlib.contextmanager
def atomic_path(path):
    """Yields a temporary path beside `path` to write the whole new file to; on leaving without an
    error it is synced to disk and renamed onto `path`, on an error it is removed."""
    path = pathlib.Path(path)
    partial = _reserve(path)
    try:
        yield partial
        with open(partial, "rb+") as written:
            os.fsync(written.fileno())
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def write_atomic(path, data: str | bytes) -> None:
    """Writes `data` (text or bytes) as the whole content of `path`, atomically (`atomic_path`)."""
    with atomic_path(path) as partial:
        if isinstance(data, bytes):
            partial.write_bytes(data)
        else:
            partial.write_text(data)
