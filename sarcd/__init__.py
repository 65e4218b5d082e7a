"""sarcd: a smooth adaptive robust (SARC) servo controller over SocketCAN."""

__version__ = "0.1.0"
