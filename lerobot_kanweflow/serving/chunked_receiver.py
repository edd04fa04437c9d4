"""One message from a stream of LeRobot's chunks, with the stream's size bounded.

LeRobot's `send_bytes_in_chunks` splits a message into `TransferState` chunks of up to 2 MB: BEGIN,
MIDDLE..., END (a message of one chunk is a single END). LeRobot's `receive_bytes_in_chunks` keeps
whatever a client sends until END; `receive_message` refuses a stream once it has carried
`max_bytes`, counting every chunk (a BEGIN restarts the message, not the count).
"""

from lerobot.transport.utils import TransferState


class StreamRefused(ValueError):
    """A stream that is not one message of LeRobot's chunks within the size limit."""


class StreamTooLarge(StreamRefused):
    pass


def receive_message(chunks, max_bytes: int) -> bytes:
    """The bytes of the first message in `chunks` (protobuf messages with `transfer_state` and `data`).

    Raises `StreamTooLarge` past `max_bytes` and `StreamRefused` for an unknown transfer state or a
    stream that ends before TRANSFER_END.
    """
    parts: list[bytes] = []
    received = 0
    for chunk in chunks:
        state = chunk.transfer_state
        if state not in (
            TransferState.TRANSFER_BEGIN,
            TransferState.TRANSFER_MIDDLE,
            TransferState.TRANSFER_END,
        ):
            raise StreamRefused(f"unknown transfer state {state}")
        data = chunk.data
        received += len(data)
        if received > max_bytes:
            raise StreamTooLarge(
                f"the stream carried more than {max_bytes} bytes (--limits.max_message_bytes)"
            )
        if state == TransferState.TRANSFER_BEGIN:
            parts = []
        parts.append(data)
        if state == TransferState.TRANSFER_END:
            return b"".join(parts)
    raise StreamRefused("the stream ended before TRANSFER_END")
