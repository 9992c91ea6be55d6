"""Where runs, sweeps and checkpoints live: a local directory or an object-store URI.

Every storage location the project reads or writes (``train`` / ``sweep --storage``, ``evaluate
--checkpoint``, ``mlflow-server --artifacts-destination``) goes through this module, so a URI
keeps its scheme from the command line to every printed path, and is opened the way Ray Train
opens it: by ``pyarrow.fs.FileSystem.from_uri``.  Credentials and the endpoint come from the
standard AWS environment (``AWS_ACCESS_KEY_ID`` / ``AWS_PROFILE`` / ``~/.aws``, ``AWS_ENDPOINT_URL``)
as read by pyarrow and botocore; nothing here configures them, and no message shows them.

:func:`check_storage` is the preflight: it turns a missing bucket, absent or rejected
credentials and an endpoint that does not answer into one :class:`StorageError` naming the URI,
before a Ray cluster or a server starts.
"""

from __future__ import annotations

import contextlib
import os
import posixpath
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

__all__ = ["StorageError", "is_uri", "resolve_storage", "join", "check_storage", "local_copy",
           "upload_directory", "list_names", "read_text"]

#: written and deleted by :func:`check_storage`: the credentials may write here, not only read
WRITE_PROBE = ".occprophet-write-check"


class StorageError(ValueError):
    """A storage location that cannot be used (a bad ``--storage``-like value: the CLI exits 2)."""


def is_uri(location: str | Path) -> bool:
    """``s3://...``, ``gs://...``, ``file:///...``: anything opened through a filesystem URI."""
    return "://" in str(location)


def resolve_storage(location: str | Path) -> str:
    """A local path made absolute (``~`` expanded), a URI as given: the form every node and
    every printed line uses."""
    text = str(location)
    return text if is_uri(text) else str(Path(text).expanduser().resolve())


def join(base: str, *parts: str) -> str:
    """``base`` with ``parts`` appended to its path; a URI keeps its scheme and query
    (``s3://b/p?endpoint_override=...``)."""
    if not is_uri(base):
        return str(Path(base, *parts))
    scheme, netloc, path, query, fragment = urlsplit(base)
    return urlunsplit((scheme, netloc, posixpath.join(path or "/", *parts), query, fragment))


def _endpoint() -> str:
    """The S3 endpoint requests go to, as the user configured it (for messages)."""
    configured = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    return configured or "the default AWS endpoint"


def _explain(what: str, uri: str, err: Exception) -> StorageError:
    """One line for an object-store failure: which of the usual causes, then pyarrow's words."""
    text = " ".join(str(err).split())
    if "NETWORK_CONNECTION" in text or "curlCode" in text:
        cause = f"the object store at {_endpoint()} does not answer (is it running? AWS_ENDPOINT_URL)"
    elif any(code in text for code in ("ACCESS_DENIED", "INVALID_ACCESS_KEY_ID",
                                       "SIGNATURE_DOES_NOT_MATCH", "403")):
        cause = "the credentials were rejected (AWS_ACCESS_KEY_ID / AWS_PROFILE)"
    else:
        cause = text
    return StorageError(f"{what} {uri}: {cause}")


def _require_aws_credentials(what: str, uri: str) -> None:
    """pyarrow sends unsigned requests when it finds no credentials, which a real bucket
    refuses with a bare 403: say what is missing instead (botocore reads the same chain)."""
    if "anonymous=true" in urlsplit(uri).query.lower():
        return
    try:
        import botocore.exceptions
        import botocore.session
    except ImportError:  # cannot tell here; the first request will
        return
    try:
        found = botocore.session.Session().get_credentials()
    except botocore.exceptions.ProfileNotFound as err:
        raise StorageError(f"{what} {uri}: {err}") from None
    if found is None:
        raise StorageError(f"{what} {uri}: no AWS credentials found (set AWS_ACCESS_KEY_ID and "
                           "AWS_SECRET_ACCESS_KEY, or AWS_PROFILE / ~/.aws/credentials)")


def _open(uri: str, what: str):
    """(pyarrow filesystem, path inside it) of ``uri``, its bucket checked; raises StorageError."""
    import pyarrow.fs

    try:
        fs, path = pyarrow.fs.FileSystem.from_uri(uri)
    except (OSError, ValueError) as err:  # unknown scheme, malformed URI, region lookup failed
        raise _explain(what, uri, err) from None
    if fs.type_name == "s3":
        _require_aws_credentials(what, uri)
    if fs.type_name != "local":
        bucket = path.split("/", 1)[0]
        try:
            found = fs.get_file_info(bucket).type != pyarrow.fs.FileType.NotFound
        except OSError as err:
            raise _explain(what, uri, err) from None
        if not found:
            raise StorageError(f"{what} {uri}: bucket {bucket!r} does not exist at {_endpoint()}")
    return fs, path


def check_storage(location: str, what: str = "--storage") -> None:
    """Can this process write under ``location``?  Local directories are left to Ray (created
    on first use, as before); a URI's bucket, credentials and endpoint are tried now, with one
    small object written and deleted.  Raises :class:`StorageError` naming ``what`` and the URI."""
    if not is_uri(location):
        return
    fs, path = _open(location, what)
    probe = posixpath.join(path, f"{WRITE_PROBE}-{uuid.uuid4().hex[:8]}")
    try:
        with fs.open_output_stream(probe) as out:
            out.write(b"ok")
        fs.delete_file(probe)
    except OSError as err:
        raise _explain(what, location, err) from None


@contextlib.contextmanager
def local_copy(location: str | Path, what: str = "checkpoint") -> Iterator[Path]:
    """A local directory with the contents of ``location``: itself when local, else a temporary
    download (removed on exit).  A URI that names no directory raises FileNotFoundError."""
    if not is_uri(location):
        yield Path(location)
        return
    import pyarrow.fs

    uri = str(location)
    fs, path = _open(uri, what)
    try:
        kind = fs.get_file_info(path).type
    except OSError as err:
        raise _explain(what, uri, err) from None
    if kind != pyarrow.fs.FileType.Directory:
        raise FileNotFoundError(f"{what} {uri} does not exist")
    with tempfile.TemporaryDirectory(prefix="occprophet-") as tmp:
        try:
            pyarrow.fs.copy_files(path, tmp, source_filesystem=fs,
                                  destination_filesystem=pyarrow.fs.LocalFileSystem())
        except OSError as err:
            raise _explain(what, uri, err) from None
        yield Path(tmp)


def upload_directory(local: str | Path, location: str) -> None:
    """Copy the files of ``local`` under ``location`` (a URI; existing files are replaced)."""
    import pyarrow.fs

    fs, path = _open(location, "upload to")
    try:
        pyarrow.fs.copy_files(str(local), path, source_filesystem=pyarrow.fs.LocalFileSystem(),
                              destination_filesystem=fs)
    except OSError as err:
        raise _explain("upload to", location, err) from None


def list_names(location: str) -> list[str]:
    """Names of the entries directly under ``location`` (local or URI; [] when it is missing)."""
    import pyarrow.fs

    if not is_uri(location):
        return sorted(p.name for p in Path(location).iterdir()) if Path(location).is_dir() else []
    fs, path = _open(location, "list")
    found = fs.get_file_info(pyarrow.fs.FileSelector(path, allow_not_found=True))
    return sorted(posixpath.basename(info.path) for info in found)


def read_text(location: str) -> str:
    """The text of one file, local or URI."""
    if not is_uri(location):
        return Path(location).read_text()
    fs, path = _open(location, "read")
    with fs.open_input_stream(path) as stream:
        return stream.read().decode()
