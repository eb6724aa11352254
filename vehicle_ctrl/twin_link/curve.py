"""ZeroMQ CURVE for the twin link: the twin is the server on both sockets, the controller the client.

A key folder (`vehicle-ctrl keys DIR`) holds both key pairs as pyzmq
certificate files:

    twin.key              the twin's public key (the controller checks the server with it)
    twin.key_secret       the twin's key pair (twin host only)
    controller.key_secret the controller's key pair (car only)
    clients/controller.key the client keys the twin accepts

The controller refuses a server that cannot prove the twin's secret key, so
a process that binds the twin's port gets no message accepted; the twin's
authenticator (ZAP) refuses every client whose public key is not in
`clients/`, so no other process can send ego poses. Both sides encrypt.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

TWIN, CONTROLLER, CLIENTS = "twin", "controller", "clients"


class CurveKeyError(ValueError):
    """A key folder is missing a file or holds a broken one; the message names it."""


@dataclass(frozen=True)
class KeyPair:
    public: bytes
    secret: bytes

    def apply(self, sock: zmq.Socket) -> None:
        sock.curve_secretkey = self.secret
        sock.curve_publickey = self.public


def make_keys(folder: str | Path) -> Path:
    """Write both key pairs into `folder` (created; secrets readable by their owner only)."""
    base = Path(folder)
    (base / CLIENTS).mkdir(parents=True, exist_ok=True)
    for name in (TWIN, CONTROLLER):
        public, secret = zmq.auth.create_certificates(base, name)
        Path(secret).chmod(0o600)
    (base / f"{CONTROLLER}.key").rename(base / CLIENTS / f"{CONTROLLER}.key")
    return base


def _load(path: Path, secret: bool) -> KeyPair:
    try:
        public, private = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise CurveKeyError(f"{path}: not a usable CURVE certificate: {exc}") from None
    if secret and private is None:
        raise CurveKeyError(f"{path}: holds no secret key")
    return KeyPair(public, private or b"")


@dataclass(frozen=True)
class ClientKeys:
    own: KeyPair
    server_public: bytes

    @classmethod
    def load(cls, folder: str | Path) -> ClientKeys:
        base = Path(folder)
        return cls(_load(base / f"{CONTROLLER}.key_secret", True), _load(base / f"{TWIN}.key", False).public)

    def apply(self, sock: zmq.Socket) -> None:
        """Before connect: this socket talks only to the twin that holds the matching secret."""
        self.own.apply(sock)
        sock.curve_serverkey = self.server_public


@dataclass(frozen=True)
class ServerKeys:
    own: KeyPair
    clients: Path

    @classmethod
    def load(cls, folder: str | Path) -> ServerKeys:
        base = Path(folder)
        clients = base / CLIENTS
        if not any(clients.glob("*.key")):
            raise CurveKeyError(f"{clients}: no client public keys (*.key): no controller could connect")
        return cls(_load(base / f"{TWIN}.key_secret", True), clients)

    def start_authenticator(self, ctx: zmq.Context) -> ThreadAuthenticator:
        """The ZAP handler of `ctx`: CURVE clients whose public key is in `clients/`, nobody else."""
        auth = ThreadAuthenticator(ctx)
        auth.start()
        auth.configure_curve(domain="*", location=str(self.clients))
        return auth

    def apply(self, sock: zmq.Socket) -> None:
        """Before bind."""
        self.own.apply(sock)
        sock.curve_server = True
