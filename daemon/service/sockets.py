"""Binding the daemon's ZeroMQ sockets: loopback unless the config allows more, and CURVE when it is configured
(docs/configuration.md, "Exposing the sockets to a network")."""

from __future__ import annotations

import logging
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from mocapd.daemon.core.config import SocketConfig, is_local
from mocapd.daemon.core.errors import ConfigError

log = logging.getLogger(__name__)


def bind(socket: zmq.Socket, settings: SocketConfig, *, section: str) -> tuple[str, ThreadAuthenticator | None]:
    """Bind ``socket`` as ``settings`` say. Returns the endpoint it is bound to (with the port chosen, for a
    ``tcp://127.0.0.1:*`` endpoint) and the ZAP authenticator started for ``curve_clients`` (one per context: the
    caller stops it before closing the context), or None. ConfigError, naming ``section``'s key, for a
    non-loopback endpoint without ``allow_remote``, an unreadable CURVE key, or an endpoint that cannot be bound
    (one without CURVE is refused as the config is loaded, unless ``insecure_remote``: :class:`SocketConfig`)."""
    if not is_local(settings.endpoint):
        if not settings.allow_remote:
            raise ConfigError(
                f"{section}.endpoint: {settings.endpoint} is not loopback; set {section}.allow_remote "
                "= true to expose it (and use CURVE: docs/configuration.md)"
            )
        if settings.insecure_remote and settings.curve_secret_key is None:
            log.warning(
                "%s: %s is reachable from the network without CURVE encryption (insecure_remote)",
                section,
                settings.endpoint,
            )
    if settings.curve_clients is not None and settings.curve_secret_key is None:
        raise ConfigError(f"{section}.curve_clients needs {section}.curve_secret_key")
    auth = _curve_server(socket, settings, section) if settings.curve_secret_key is not None else None
    try:
        socket.bind(settings.endpoint)
    except zmq.ZMQError as e:
        if auth is not None:
            auth.stop()
        raise ConfigError(f"{section}.endpoint: cannot bind {settings.endpoint}: {e}") from e
    endpoint = socket.getsockopt_string(zmq.LAST_ENDPOINT)
    log.info("%s bound to %s%s", section, endpoint, " (CURVE)" if settings.curve_secret_key else "")
    return endpoint, auth


def _curve_server(socket: zmq.Socket, settings: SocketConfig, section: str) -> ThreadAuthenticator | None:
    try:
        public, secret = zmq.auth.load_certificate(settings.curve_secret_key)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{section}.curve_secret_key: cannot read {settings.curve_secret_key}: {e}") from e
    if secret is None:
        raise ConfigError(
            f"{section}.curve_secret_key: {settings.curve_secret_key} holds no secret key "
            "(the *.key_secret file is needed)"
        )
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_server = True
    if settings.curve_clients is None:
        return None
    clients = Path(settings.curve_clients)
    if not clients.is_dir():
        raise ConfigError(f"{section}.curve_clients: {clients} is not a directory of public key files")
    auth = ThreadAuthenticator(socket.context, log=logging.getLogger(f"{__name__}.zap"))
    auth.start()
    auth.configure_curve(domain="*", location=str(clients))
    return auth


class BoundSocket:
    """A socket of the daemon bound as its config section says (:func:`bind`), with the ZAP authenticator that
    goes with it. ``context``: the ZeroMQ context to use; by default a new one, owned and terminated with the
    socket. ``options``: socket options set before binding. Not thread-safe: one thread uses it."""

    def __init__(
        self,
        socket_type: int,
        settings: SocketConfig,
        *,
        section: str,
        context: zmq.Context | None = None,
        options: dict[int, int] | None = None,
    ):
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        self.socket = self._context.socket(socket_type)
        self.socket.setsockopt(zmq.LINGER, 0)
        for option, value in (options or {}).items():
            self.socket.setsockopt(option, value)
        self._auth: ThreadAuthenticator | None = None
        try:
            self.endpoint, self._auth = bind(self.socket, settings, section=section)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Close the socket, stop its authenticator, and terminate the context if it is ours; safe twice."""
        if self.socket.closed:
            return
        self.socket.close(linger=0)
        if self._auth is not None:
            self._auth.stop()
        if self._own_context:
            self._context.term()

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
