"""isobath's one schema: bus messages, key expressions, and the vehicle link's frames."""

from proto.arrays import ArrayError, decode_array, encode_array
from proto.schema import Message, ProtoError

__all__ = ["ArrayError", "Message", "ProtoError", "decode_array", "encode_array"]
