"""The Zenoh bus under every service: the key space, the wire codecs, and sessions (DESIGN.md, Wire)."""
