"""An object store's errors in one line: the URL, and what went wrong in plain words.

Through fsspec, S3 (s3fs over botocore) raises ``OSError`` subclasses for what the store refuses
(``PermissionError`` for 403s, ``FileNotFoundError`` for 404s and missing buckets), but botocore's own
errors are not ``OSError``: no credentials (``NoCredentialsError``), an endpoint that does not answer
(``EndpointConnectionError``), a ``ClientError`` that s3fs does not map. :func:`store_error` turns any
of them into an ``OSError`` whose ``filename`` is the URL and whose ``strerror`` says the problem, so
that a command prints it as its one error line; :func:`missing_bucket` tells a missing bucket from a
missing object. botocore is never imported here: an error can only be botocore's once it is loaded.
"""

from __future__ import annotations

import errno
import sys

# Stores whose first path component is a bucket.
BUCKET_PROTOCOLS = {"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss"}
# botocore ClientError codes (and the HTTP statuses s3fs falls back on) that mean "not allowed".
DENIED_CODES = {
    "AccessDenied",
    "AllAccessDisabled",
    "ExpiredToken",
    "InvalidAccessKeyId",
    "InvalidToken",
    "SignatureDoesNotMatch",
    "RequestTimeTooSkewed",
    "403",
}
MISSING_CODES = {"NoSuchBucket", "NoSuchKey", "404"}
CREDENTIALS = "set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or AWS_PROFILE"
DENIED = "check the credentials and the bucket's permissions"


def _botocore_exceptions():
    return sys.modules.get("botocore.exceptions")


def store_error(error: BaseException, url: str) -> OSError | None:
    """``error`` raised by a filesystem call on ``url`` as an ``OSError`` naming ``url``, or ``None`` when
    it is not an I/O or store error (a bug is left to propagate as it is).

    The class says the kind (``PermissionError``: denied or no credentials; ``ConnectionError``: the
    store cannot be reached; ``FileNotFoundError``; else ``OSError``), ``strerror`` the problem.
    """
    if isinstance(error, OSError):
        problem = error.strerror or str(error) or type(error).__name__
        if isinstance(error, PermissionError):
            return PermissionError(error.errno, f"access denied ({problem}); {DENIED}", url)
        kind = type(error) if type(error).__module__ == "builtins" else OSError
        return kind(error.errno, problem, url)
    boto = _botocore_exceptions()
    if boto is None:
        return None
    if isinstance(error, boto.NoCredentialsError | boto.PartialCredentialsError):
        return PermissionError(None, f"no credentials for the object store ({error}); {CREDENTIALS}", url)
    if isinstance(error, boto.ConnectionError | boto.HTTPClientError):
        return ConnectionError(None, f"cannot reach the object store ({error}); check AWS_ENDPOINT_URL", url)
    if isinstance(error, boto.ClientError):
        details = error.response.get("Error", {})
        code, message = str(details.get("Code", "?")), details.get("Message") or str(error)
        if code in DENIED_CODES:
            return PermissionError(None, f"access denied ({code}: {message}); {DENIED}", url)
        if code in MISSING_CODES:
            return FileNotFoundError(errno.ENOENT, f"not found ({code}: {message})", url)
        return OSError(None, f"the object store refused the request ({code}: {message})", url)
    if isinstance(error, boto.BotoCoreError):
        return OSError(None, f"object store error ({type(error).__name__}: {error})", url)
    return None


def missing_bucket(fs, path: str) -> str | None:
    """The bucket of ``path`` (inside ``fs``) when the store has no such bucket, else ``None`` (also for
    stores without buckets). Call it after a ``FileNotFoundError``, to say which of the two is missing."""
    protocols = fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,)
    bucket = path.strip("/").split("/", 1)[0]
    if not bucket or not set(protocols) & BUCKET_PROTOCOLS:
        return None
    try:
        fs.info(bucket)
    except FileNotFoundError:
        return bucket
    except Exception:  # the question was only whether it is absent
        return None
    return None
