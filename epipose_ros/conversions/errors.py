"""The error every conversion raises: a message that cannot be converted, and its cause."""

from __future__ import annotations


class MessageError(ValueError):
    """A message that cannot be converted; the text names the field and what to fix.

    ``cause`` is a short key for counting (``rejected_<cause>`` in a node's diagnostics):
    'stamp', 'cloud_fields', 'cloud_layout', 'image_encoding', 'image_layout', 'image_size',
    'image_too_large', 'compressed_format', 'compressed_decode', 'camera_info', 'extrinsics',
    'tf' or 'pose_shape'.
    """

    def __init__(self, text: str, cause: str = "malformed"):
        super().__init__(text)
        self.cause = cause
