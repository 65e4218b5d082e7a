"""The bytes on the wire: DBC-backed codecs of our frames and ODrive's, and the state enums."""
