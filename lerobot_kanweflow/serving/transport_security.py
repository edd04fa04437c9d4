"""Optional protection of the server's port beyond loopback: a shared token and TLS.

- `TokenInterceptor`: every RPC must carry the metadata `authorization: Bearer <token>` (what
  `grpc.access_token_call_credentials(token)` sends over TLS, or `metadata=` on a plain channel);
  others are answered `UNAUTHENTICATED` before any of their bytes are decoded.
- `server_credentials`: TLS with gRPC's own SSL credentials from a PEM certificate chain and key.

LeRobot's `robot_client` opens a plain channel and sends no metadata: it reaches a server on another
machine through an SSH tunnel to the server's 127.0.0.1 port instead.
"""

import hmac
import stat
from pathlib import Path

import grpc

TOKEN_METADATA_KEY = "authorization"
TOKEN_SCHEME = "Bearer "


def read_token(path: str) -> bytes:
    """The shared token in the file `path` (surrounding whitespace dropped); ValueError if it is empty or
    readable by its group or others (anyone who can read it can drive the robot)."""
    mode = stat.S_IMODE(Path(path).stat().st_mode)
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(
            f"auth_token_file={path!r} is open to its group or others (mode {mode:o}): whoever reads the token can "
            "drive the robot; make it readable by its owner only (chmod 600)"
        )
    token = Path(path).read_bytes().strip()
    if not token:
        raise ValueError(f"auth_token_file={path!r} is empty")
    return token


def server_credentials(cert_path: str, key_path: str) -> grpc.ServerCredentials:
    """TLS credentials from a PEM certificate chain and its private key."""
    return grpc.ssl_server_credentials([(Path(key_path).read_bytes(), Path(cert_path).read_bytes())])


def _refuse(request_or_iterator, context):
    context.abort(
        grpc.StatusCode.UNAUTHENTICATED, "missing or wrong token (metadata 'authorization: Bearer <token>')"
    )


class TokenInterceptor(grpc.ServerInterceptor):
    """Answers `UNAUTHENTICATED` to every RPC without the token (compared in constant time)."""

    def __init__(self, token: bytes):
        self._expected = TOKEN_SCHEME.encode() + token

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        supplied = [
            value
            for key, value in handler_call_details.invocation_metadata or ()
            if key == TOKEN_METADATA_KEY
        ]
        value = supplied[0] if len(supplied) == 1 else ""
        if hmac.compare_digest(value.encode() if isinstance(value, str) else value, self._expected):
            return handler
        if handler.request_streaming and handler.response_streaming:
            return grpc.stream_stream_rpc_method_handler(_refuse)
        if handler.request_streaming:
            return grpc.stream_unary_rpc_method_handler(_refuse)
        if handler.response_streaming:
            return grpc.unary_stream_rpc_method_handler(_refuse)
        return grpc.unary_unary_rpc_method_handler(_refuse)
