"""A publisher that hands serialized messages to the middleware with the GIL released.

The stack publishes its per-sample messages as CDR bytes (``stack_contract.samples``).
rclpy's ``Publisher.publish(bytes)`` holds the GIL for the whole call, and with a reader
matched (the recorder) that call is Fast DDS's synchronous write and the reader's wake-up:
~45 µs a message on this machine, five messages a sample. In the composed loop process the
observers' thread publishes while the loop thread waits for the GIL at each of its socket
calls, so every write of an observer delayed a command.

:class:`RawPublisher` is rclpy's publisher (``node.create_publisher(...,
publisher_class=RawPublisher)``) whose ``publish(bytes)`` calls rcl's
``rcl_publish_serialized_message`` through ctypes, which releases the GIL for the call:
the write runs beside the loop on the other core. Messages (not bytes) go through rclpy as
before; the publisher's lifetime is guarded as rclpy's own publish guards it. Where the
process has no librcl mapped (no rclpy loaded), or the library lacks the function, it is
rclpy's publish, and :func:`releases_gil` says so.
"""

from __future__ import annotations

import ctypes
from functools import cache

from rclpy.publisher import Publisher

RCL_RET_OK = 0


class _Uint8Array(ctypes.Structure):
    """rcutils_uint8_array_t (rcl_serialized_message_t): buffer, length, capacity, allocator."""

    _fields_ = (("buffer", ctypes.c_char_p), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", ctypes.c_void_p * 5))


class _ErrorString(ctypes.Structure):
    _fields_ = (("text", ctypes.c_char * 1024),)  # rcutils_error_string_t


@cache
def _rcl():
    """(rcl_publish_serialized_message, rcutils_get_error_string, rcutils_reset_error) from the
    librcl and librcutils rclpy loaded, or None."""
    paths = {}
    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.rstrip().rpartition(" ")[2]
                for name in ("librcl.so", "librcutils.so"):
                    if path.endswith("/" + name):
                        paths.setdefault(name, path)
        rcl, rcutils = ctypes.CDLL(paths["librcl.so"]), ctypes.CDLL(paths["librcutils.so"])
        publish = rcl.rcl_publish_serialized_message
        error, reset = rcutils.rcutils_get_error_string, rcutils.rcutils_reset_error
    except (OSError, KeyError, AttributeError):
        return None
    publish.argtypes = (ctypes.c_void_p, ctypes.POINTER(_Uint8Array), ctypes.c_void_p)
    publish.restype = ctypes.c_int
    error.argtypes, error.restype = (), _ErrorString
    reset.argtypes, reset.restype = (), None
    return publish, error, reset


def releases_gil() -> bool:
    """Whether :class:`RawPublisher` writes with the GIL released in this process."""
    return _rcl() is not None


class RawPublisher(Publisher):
    def publish(self, msg) -> None:
        functions = _rcl() if isinstance(msg, bytes) else None
        if functions is None:
            super().publish(msg)
            return
        publish, error, reset = functions
        message = _Uint8Array(msg, len(msg), len(msg))
        with self.handle:  # not destroyed while it writes (as rclpy's publish)
            ret = publish(self.handle.pointer, ctypes.byref(message), None)
        if ret != RCL_RET_OK:
            text = error().text.decode(errors="replace")
            reset()
            raise RuntimeError(f"publishing on {self.topic_name} failed (rcl {ret}): {text}")
