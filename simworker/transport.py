"""Opening Zenoh sessions: one place that turns our command-line options into a Zenoh config.

``--zenoh-config FILE`` is a complete Zenoh JSON5 config (for example one of ``deploy/zenoh/*.json5``
with user/password or TLS settings); ``--connect``/``--listen`` endpoints and the mode are applied on
top of it. Without a config file and with explicit endpoints, multicast scouting is switched off so a
process only talks to the endpoints it was given.

Credentials never live in a config file of the repository: with ``DEEPSIMHO_ZENOH_USER`` (worker,
trainer or observer: the roles of deploy/zenoh/router-secure.json5) and ``DEEPSIMHO_ZENOH_PASSWORD_FILE``
(a file holding the password, e.g. a compose or Kubernetes secret) set, the session logs in with them.

Zenoh's shared-memory transport is switched off in every session opened here, config file or not.
With it on (Zenoh 1.10's default), every new client session on the same host as a worker (each
``trainer label`` run, each trainer restart) left about 16 MiB behind in that worker and in the router,
for good: about 1 GB per DexYCB epoch of short jobs (docs/operations.md has the measurement). Our
messages are msgpack bytes, never SHM buffers, so nothing is lost by it.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time

import zenoh

log = logging.getLogger("simworker.transport")


USER_ENV = "DEEPSIMHO_ZENOH_USER"
PASSWORD_FILE_ENV = "DEEPSIMHO_ZENOH_PASSWORD_FILE"


class ConnectError(RuntimeError):
    """No session could be opened within the time allowed."""


def make_config(mode: str, connect=(), listen=(), config_file: str | None = None) -> zenoh.Config:
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if not config_file and (connect or listen):
        config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory/enabled", "false")
    user, password = credentials_from_env()
    if user:
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config


def login_of(config_file: str | None = None) -> str | None:
    """The user name this process logs in with (DEEPSIMHO_ZENOH_USER, else the config file's
    ``transport.auth.usrpwd.user``), or None on a mesh without logins."""
    user = make_config("client", (), (), config_file).get_json("transport/auth/usrpwd/user")
    user = json.loads(user) if user else None
    return user if isinstance(user, str) and user else None


def credentials_from_env(env=None) -> tuple[str | None, str | None]:
    """(user, password) from DEEPSIMHO_ZENOH_USER and the file DEEPSIMHO_ZENOH_PASSWORD_FILE names, or
    (None, None). Raises ConnectError naming what is missing or unreadable."""
    env = os.environ if env is None else env
    user, path = env.get(USER_ENV), env.get(PASSWORD_FILE_ENV)
    if not user and not path:
        return None, None
    if not user or not path:
        raise ConnectError(f"set both {USER_ENV} and {PASSWORD_FILE_ENV}, or neither")
    try:
        password = open(path, encoding="utf-8").read().strip()
    except OSError as exc:
        raise ConnectError(f"{PASSWORD_FILE_ENV}={path}: cannot read the password: {exc.strerror}") from None
    if not password:
        raise ConnectError(f"{PASSWORD_FILE_ENV}={path}: the file is empty")
    return user, password


def open_session(mode: str, connect=(), listen=(), config_file: str | None = None,
                 retry_s: float = 0.0) -> zenoh.Session:
    """Open a session; in client mode keep trying for ``retry_s`` seconds (a router that starts after
    its workers, as in docker compose). Raises ConnectError with Zenoh's reason after that."""
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return zenoh.open(make_config(mode, connect, listen, config_file))
        except zenoh.ZError as exc:
            reason = str(exc).split(" at ")[0]
            if time.monotonic() >= deadline:
                where = ", ".join(connect) or "the configured endpoints"
                raise ConnectError(f"could not open a Zenoh {mode} session to {where}: {reason}") from None
            log.warning("cannot connect yet (%s); retrying", reason)
            time.sleep(1.0)


def free_loopback_endpoint() -> str:
    """A TCP endpoint on 127.0.0.1 with a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
