"""The control token: the credential of the commands that act on the daemon (docs/protocol.md, "Authorisation").

At start the daemon writes a fresh random token into a file (``control.token_file``) that its own group may read
(mode 0640: the ``mocapd`` group under systemd), and removes it when it stops; a client reads it and sends it in the
requests of act commands. Whoever can read the file may act on the daemon; anyone else may only read its status.

Where the file is when ``control.token_file`` is not set (:func:`default_path`): ``$RUNTIME_DIRECTORY/control.token``
(systemd's ``RuntimeDirectory=mocapd``: ``/run/mocapd/control.token``), else ``$XDG_RUNTIME_DIR/mocapd-control.token``
(the daemon run by hand in a login session), else ``mocapd-control-<uid>.token`` in the temporary folder (``/tmp``:
its sticky bit keeps others from replacing it). A client looks there, in its own environment, then in
:data:`SERVICE_PATH` (:func:`default_paths`).
"""

from __future__ import annotations

import os
import secrets
import tempfile
from collections.abc import Mapping
from pathlib import Path

from mocapd.daemon.core.errors import ConfigError, MocapError

NAME = "control.token"
SERVICE_PATH = Path("/run/mocapd") / NAME
"""The token file of the systemd service (``RuntimeDirectory=mocapd``)."""
MODE = 0o640
"""The owner writes, its group reads, nobody else."""
MAX_BYTES = 1024
"""A token file is read up to this long (a token is 43 characters)."""


def new_token() -> str:
    """A fresh token: 32 random bytes (:mod:`secrets`), as 43 URL-safe characters."""
    return secrets.token_urlsafe(32)


def default_path(environ: Mapping[str, str] = os.environ) -> Path:
    """Where the daemon writes its token when ``control.token_file`` is not set (the module's docstring)."""
    if environ.get("RUNTIME_DIRECTORY"):
        return Path(environ["RUNTIME_DIRECTORY"].split(":")[0]) / NAME
    if environ.get("XDG_RUNTIME_DIR"):
        return Path(environ["XDG_RUNTIME_DIR"]) / f"mocapd-{NAME}"
    return Path(tempfile.gettempdir()) / f"mocapd-control-{os.getuid()}.token"


def default_paths(environ: Mapping[str, str] = os.environ) -> tuple[Path, ...]:
    """Where a client looks for the token when told nothing: the daemon's default in the client's environment (a
    daemon run by hand by the same user), then the service's."""
    return tuple(dict.fromkeys((default_path(environ), SERVICE_PATH)))


def configured(token_file: str | None) -> Path:
    """The token file of the ``control.token_file`` setting (None: :func:`default_path`)."""
    return default_path() if token_file is None else Path(token_file)


def create(path: Path, token: str) -> None:
    """Write ``token`` into ``path``, mode :data:`MODE`, atomically: it is written into a new file beside it, which
    then replaces whatever was at ``path`` (a symbolic link there is replaced, not followed). The folder must exist.
    ConfigError naming the file and ``control.token_file`` when it cannot be written."""
    try:
        fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
        try:
            with os.fdopen(fd, "wb") as f:
                os.fchmod(f.fileno(), MODE)
                f.write(token.encode() + b"\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(temporary, path)
        except BaseException:
            os.unlink(temporary)
            raise
    except OSError as e:
        raise ConfigError(
            f"control.token_file: cannot write {path}: {e.strerror} (its folder must exist and be "
            "the daemon's to write; docs/configuration.md)"
        ) from e


def remove(path: Path, token: str) -> None:
    """Remove the token file at ``path`` if it still holds ``token`` (another daemon may have written its own
    since)."""
    try:
        if read(path) == token:
            path.unlink()
    except MocapError:
        pass  # gone already, or no longer ours to read


def read(path: Path) -> str:
    """The token in the file at ``path``; MocapError naming the file when it cannot be read or holds none."""
    try:
        with open(path, "rb") as f:
            text = f.read(MAX_BYTES)
    except OSError as e:
        raise MocapError(f"cannot read the control token from {path}: {e.strerror}") from e
    token = text.decode("ascii", "replace").strip()
    if not token:
        raise MocapError(f"{path} holds no control token")
    return token
