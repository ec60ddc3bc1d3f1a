"""OpenIGTLink for the stream: IMAGE messages in, force estimates out.

- :class:`IgtlSource` (``--source igtl:HOST:PORT``) — an OpenIGTLink server that 3D Slicer
  or any pyigtl client sends IMAGE messages to, or (``igtl-client:HOST:PORT``) a client of
  a server that pushes them such as PlusServer; axes, spacing and scalar types in
  :mod:`.image`, limits and checks in :mod:`.wire` and :mod:`.source`.
- :class:`IgtlPublisher` (``--out igtl:HOST:PORT``) — an OpenIGTLink server that sends each
  estimate as a TRANSFORM (translation = force in mN) and a STRING (the JSON estimate) to
  every connected receiver such as 3D Slicer (:mod:`.sink`).
- :func:`image_message` builds the IMAGE a sender would send for a (Z, Y, X) volume.

pyigtl packs and unpacks the messages; the sockets, limits and threads are ours.
"""

from hybridforce.stream.igtl.image import ImageVolume, decode_image, image_message
from hybridforce.stream.igtl.sink import IgtlPublisher, estimate_messages
from hybridforce.stream.igtl.source import DEFAULT_IGTL_PORT, IgtlSource
from hybridforce.stream.igtl.wire import IgtlMessage, MessageError, read_message

__all__ = ["IgtlSource", "IgtlPublisher", "image_message", "decode_image", "ImageVolume",
           "estimate_messages", "read_message", "IgtlMessage", "MessageError",
           "DEFAULT_IGTL_PORT"]
